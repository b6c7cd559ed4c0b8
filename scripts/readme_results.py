"""Write the README's "Results of the default run" block from reports/tables/ (the measured rows
only; the tables keep the paper's reported rows beside them). One source for the numbers: run it
after `make repro` (``python scripts/readme_results.py``); ``--check`` exits 1 if the README's
block differs from what the tables give.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- results:begin (scripts/readme_results.py) -->", "<!-- results:end -->"
TABLES = ("libero", "mimicgen")      # Table 3 re-arranges Table 1's measured rows: linked, not repeated


def measured_block(tables_dir: Path) -> str:
    """Each table's title, header and '(ours)' rows, and the notes an earlier table did not give."""
    parts, seen_notes = [], []
    for name in TABLES:
        path = tables_dir / f"{name}.md"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such table; run `make repro` first")
        lines = path.read_text().splitlines()
        title = next((x for x in lines if x.startswith("### ")), f"### {name}")
        rows = [x for x in lines if x.startswith("|")]
        if len(rows) < 2:
            raise ValueError(f"{path}: no markdown table")
        ours = [x for x in rows[2:] if "(ours)" in x]
        notes = [x for x in lines if x.startswith("- ") and x not in seen_notes]   # each note once
        seen_notes += notes
        parts.append("\n".join([f"**{title[4:]}** (measured rows; [all rows]({path.relative_to(ROOT).as_posix()}))",
                                "", rows[0], rows[1], *ours, "", *notes]))
    return "\n\n".join(parts)


def render(readme: str, block: str) -> str:
    if BEGIN not in readme or END not in readme:
        raise ValueError(f"README.md: markers {BEGIN!r} ... {END!r} not found")
    head, rest = readme.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{block}\n{END}{tail}"


def main(argv: list[str]) -> int:
    readme_path = ROOT / "README.md"
    readme = readme_path.read_text()
    new = render(readme, measured_block(ROOT / "reports" / "tables"))
    if "--check" in argv:
        if new != readme:
            print("README.md: the results block differs from reports/tables/ (run scripts/readme_results.py)")
            return 1
        return 0
    readme_path.write_text(new)
    print(f"README.md: results block written from {ROOT / 'reports' / 'tables'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
