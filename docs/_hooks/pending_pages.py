"""An MkDocs hook: a page that a script generates later is in the nav before it exists.

A results page (``docs/results/baselines.md``, written by ``scripts/fair_baselines_report.py`` from the fair
baseline study's runs; the pages of :data:`PENDING`) is in the nav before its first run. Until it is
committed, the build puts a stub in its place, so that ``mkdocs build --strict`` keeps failing on every *other*
missing nav entry or link. Once the file exists, the stub is never made.
"""

from mkdocs.structure.files import File

# The generated pages the nav holds ahead of their script's first run: {page: the script that writes it}.
PENDING = {"results/vmas.md": "scripts/vmas_report.py",
           "results/baselines_tuning.md": "scripts/baselines_tuning_report.py",
           "results/baselines.md": "scripts/fair_baselines_report.py"}


def stub(page: str, script: str) -> str:
    return (f"# Not generated yet\n\nThis page, `docs/{page}`, is written by `python {script}` from its study's "
            "runs (`python scripts/reproduce.py` makes the runs and the page). It is not in this checkout yet.\n")


def on_files(files, config):
    for page, script in PENDING.items():
        if files.get_file_from_path(page) is None:
            files.append(File.generated(config, page, content=stub(page, script)))
    return files
