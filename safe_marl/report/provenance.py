"""Where a results page came from: the behaviour fingerprint of every study it was made from, and its command.

A finished run of the reproduction holds ``fingerprint.json`` (``{"study": ..., "fingerprint": ...}``, written
by ``scripts/reproduce.py``). A report gathers those of the runs it read (:func:`gather`) and records them
(:func:`stamp`) twice: as a line on the page, under its regenerate command, and in ``provenance.json`` beside the
page, which ``scripts/results_status.py`` compares with today's fingerprints (:func:`page_states`). A run without
the file (made by hand, or before runs were keyed by behaviour) makes its study's fingerprint unknown, and a page
with an unknown study is never current.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from safe_marl.diskio import write_text_atomic

FINGERPRINT_FILE = "fingerprint.json"
INDEX_FILE = "provenance.json"
_BEGIN, _END = "<!-- provenance -->", "<!-- /provenance -->"
NOTES_SUFFIX = "notes.md"  # notes are a page's input, not a page


def _read_json(path: Path) -> dict | None:
    try:
        with open(path, encoding="utf-8") as f:
            value = json.load(f)
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def gather(run_dirs: Iterable[str | Path]) -> dict[str, str | None]:
    """``{study: fingerprint}`` of the runs under ``run_dirs`` (each a run folder or a folder of runs); ``None``
    where a study's runs carry no fingerprint, or more than one."""
    seen: dict[str, set[str | None]] = {}
    for top in map(Path, run_dirs):
        folders = [top] if (top / "run.json").is_file() else sorted(p for p in top.iterdir() if p.is_dir())
        for folder in folders:
            mark = _read_json(folder / FINGERPRINT_FILE)
            info = _read_json(folder / "run.json") or {}
            study = (mark or {}).get("study") or info.get("study")
            if isinstance(study, str):
                fp = (mark or {}).get("fingerprint")
                seen.setdefault(study, set()).add(fp if isinstance(fp, str) else None)
    return {s: next(iter(fps)) if len(fps) == 1 else None for s, fps in sorted(seen.items())}


def provenance_line(studies: dict[str, str | None]) -> str:
    made = ", ".join(f"`{s}` {fp or 'unknown'}" for s, fp in studies.items()) or "no recorded study"
    return (f"{_BEGIN}Made from the runs of these studies (behaviour fingerprints): {made}. "
            f"`python scripts/results_status.py` says whether they are today's.{_END}")


def stamp(page: Path, studies: dict[str, str | None], command: str, note: str | None = None) -> None:
    """Write ``studies`` onto ``page`` (a line under its ``Regenerate`` line, replacing an earlier one) and into the
    ``provenance.json`` beside it, with the command that regenerates it (and a ``note`` where there is one)."""
    lines = [line for line in page.read_text(encoding="utf-8").splitlines() if not line.startswith(_BEGIN)]
    at = next((i + 1 for i, line in enumerate(lines) if line.startswith("Regenerate")), min(1, len(lines)))
    lines[at:at] = ["", provenance_line(studies)] if at < len(lines) and lines[at - 1].strip() else \
        [provenance_line(studies)]
    write_text_atomic(page, "\n".join(lines) + "\n", "the page's provenance")
    index_path = page.parent / INDEX_FILE
    index = _read_json(index_path) or {}
    entry = {"studies": studies, "command": command}
    if note:
        entry["note"] = note
    index[page.name] = entry
    write_text_atomic(index_path, json.dumps(dict(sorted(index.items())), indent=1) + "\n",
                      "the pages' provenance index")


_COMMAND = re.compile(r"^Regenerate[^`]*`([^`]+)`")


def regenerate_command(page: Path) -> str | None:
    """The command on the page's ``Regenerate`` line (``None`` without one)."""
    for line in page.read_text(encoding="utf-8").splitlines():
        found = _COMMAND.match(line)
        if found:
            return found.group(1)
    return None


def studies_under(command: str, root_name: str) -> list[str]:
    """The studies whose runs ``command`` reads from ``.../<root_name>/<study>[/...]`` (in the order named)."""
    found = re.findall(rf"(?:^|[\s/]){re.escape(root_name)}/([A-Za-z0-9_]+)", command)
    return list(dict.fromkeys(found))


@dataclass(frozen=True)
class PageState:
    """One page: ``current`` or ``stale``, and why (the studies that differ from today's, or a note)."""

    page: str
    current: bool
    why: str


def pages(results: Path) -> list[Path]:
    """Every page under ``results``: the Markdown files that are not notes."""
    return sorted(p for p in results.rglob("*.md") if not p.name.endswith(NOTES_SUFFIX))


def recorded(results: Path) -> dict[str, dict]:
    """``{page path relative to results: its provenance entry}`` from every ``provenance.json`` under ``results``."""
    out = {}
    for index_path in sorted(results.rglob(INDEX_FILE)):
        for name, entry in (_read_json(index_path) or {}).items():
            if isinstance(entry, dict):
                out[(index_path.parent / name).relative_to(results).as_posix()] = entry
    return out


def studies_named(results: Path) -> set[str]:
    """Every study some page records."""
    return {s for entry in recorded(results).values() for s in (entry.get("studies") or {})}


def page_states(results: Path, current: dict[str, str]) -> list[PageState]:
    """Each page's state against ``current`` (``{study: today's fingerprint}``)."""
    entries = recorded(results)
    out = []
    for page in pages(results):
        rel = page.relative_to(results).as_posix()
        entry = entries.get(rel)
        if entry is None:
            out.append(PageState(rel, False, "no provenance recorded"))
            continue
        studies = entry.get("studies") or {}
        stale = [s for s, fp in studies.items() if fp is None or current.get(s) != fp]
        why = ", ".join(f"{s} ({'unknown' if studies[s] is None else studies[s]} made it, {current.get(s, '?')} now)"
                        for s in stale)
        if entry.get("note") and stale:
            why += f"; {entry['note']}"
        out.append(PageState(rel, not stale and bool(studies), why or ("no study recorded" if not studies else "")))
    return out
