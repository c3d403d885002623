"""Safety layers: learned linear safety-signal models (RASM, RSGSM, RGSM^n) and the action corrections."""

from safe_marl.safety.analytic import AnalyticSignalModel, exact_signal_gradients
from safe_marl.safety.build import CHOICES, SIGNAL_MODELS, build_safety_layer
from safe_marl.safety.joint import JointProjection, joint_projection
from safe_marl.safety.joint_layer import JointSafetyLayer
from safe_marl.safety.layer import SOLVERS, SafetyLayer
from safe_marl.safety.model import ConstraintModel, HeadBank
from safe_marl.safety.pretrain import (
    PretrainLog,
    PretrainSettings,
    collect_transitions,
    evaluate_constraint_model,
    load_constraint_model,
    measure_quality,
    pretrain_constraint_model,
    save_constraint_model,
)
from safe_marl.safety.quality import ModelQuality, gradient_quality
from safe_marl.safety.projection import ExactProjection, closed_form_correction, exact_correction
from safe_marl.safety.transform import SafetyTransform

__all__ = [
    "CHOICES", "SIGNAL_MODELS", "SOLVERS", "AnalyticSignalModel", "ConstraintModel", "ExactProjection", "HeadBank",
    "JointProjection", "JointSafetyLayer", "ModelQuality", "PretrainLog", "PretrainSettings", "SafetyLayer",
    "SafetyTransform", "build_safety_layer", "closed_form_correction", "collect_transitions",
    "evaluate_constraint_model", "exact_correction", "exact_signal_gradients", "gradient_quality", "joint_projection",
    "load_constraint_model", "measure_quality", "pretrain_constraint_model", "save_constraint_model",
]
