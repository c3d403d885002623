"""Draw the safety layer's correction of one 2-D action: docs/figures/correction.png.

    python docs/figures/draw_correction.py [--out docs/figures/correction.png]

One agent, two linearised signal rows ``c_k + g_k^T a <= 0`` and the action box ``[-1, 1]^2``. The proposal
``mu`` breaks both rows. The closed form (thesis eq. 2.8-2.9) moves ``mu`` along the most violated row's
gradient only, so it can land outside the other row; the exact solver projects onto every row and the box. Both
corrections are computed by the library's own functions, on the example of docs/concepts/safety_layers.md.
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from safe_marl.safety import closed_form_correction, exact_correction  # noqa: E402

OUT = Path(__file__).resolve().parent / "correction.png"
# The example of docs/concepts/safety_layers.md: shapes (d,), (K, d), (K,) with d = 2, K = 2.
MU = torch.tensor([0.8, 0.7])
G = torch.tensor([[1.0, 0.3], [0.2, 1.0]])
C = torch.tensor([-0.2, -0.1])
LABEL_AT = ((-0.62, 0.93), (-0.98, 0.36))  # where each row's label goes, beside its line


def corrections() -> tuple[torch.Tensor, torch.Tensor]:
    """``(closed-form action (2,), exact action (2,))`` for the example."""
    closed, _ = closed_form_correction(MU, G, C)
    exact = exact_correction(MU, G, C, low=-1.0, high=1.0)
    return closed, exact.action


def draw(out: Path) -> Path:
    closed, exact = corrections()
    fig, ax = plt.subplots(figsize=(5.2, 6.0), dpi=100)
    grid = torch.linspace(-1, 1, 401)
    a_x, a_y = torch.meshgrid(grid, grid, indexing="xy")
    actions = torch.stack((a_x, a_y), -1)  # (401, 401, 2)
    rows = C + actions @ G.T  # (401, 401, K): c_k + g_k^T a
    ax.contourf(a_x, a_y, (rows <= 0).all(-1).float(), levels=[0.5, 1.5], colors=["#cfe8cf"])
    line = torch.linspace(-1.2, 1.2, 2)
    for k, ((g, c), label_at) in enumerate(zip(zip(G, C), LABEL_AT)):
        # c + g_x a_x + g_y a_y = 0, drawn as a_y(a_x) (g_y != 0 in this example)
        ax.plot(line, -(c + g[0] * line) / g[1], color="#555555", lw=1.2)
        ax.annotate(f"row {k + 1}: $c_{k + 1} + g_{k + 1}^T a = 0$", xy=label_at, fontsize=8, color="#333333")
    ax.plot([-1, 1, 1, -1, -1], [-1, -1, 1, 1, -1], color="black", lw=0.8, ls=":")
    for end, colour, label in ((closed, "#d62728", "closed form (most violated row only)"),
                               (exact, "#1f77b4", "exact (every row and the box)")):
        ax.annotate("", xy=end.tolist(), xytext=MU.tolist(),
                    arrowprops=dict(arrowstyle="->", color=colour, lw=1.6))
        ax.plot(*end.tolist(), "o", color=colour, label=f"$a^*$, {label}")
    ax.plot(*MU.tolist(), "ko", label=r"proposal $\mu$")
    ax.set(xlim=(-1.05, 1.05), ylim=(-1.05, 1.05), xlabel="$a_x$", ylabel="$a_y$", aspect="equal",
           title="One agent's correction (green: predicted safe set)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), fontsize=8, frameon=False)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT)
    print(draw(parser.parse_args().out))


if __name__ == "__main__":
    main()
