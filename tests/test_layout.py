"""Source layout: no import cycle inside ``lada/`` and no module over 500 lines in ``lada/`` or ``pipeline/``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 500


def test_lada_has_no_import_cycle():
    """scripts/import_cycles.py counts function-level imports too: a lazy import does not hide a cycle."""
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "import_cycles.py"), str(ROOT / "lada")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("no import cycle in "), out.stdout


def test_the_scan_finds_a_lazy_cycle_and_resolves_submodule_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from pkg.a import f\n")
    (pkg / "a.py").write_text("from pkg import b\n\ndef f():\n    return b\n")
    (pkg / "b.py").write_text("def g():\n    from .a import f\n    return f\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "c.py").write_text("from .. import a\nfrom pkg.sub import d\n")
    (pkg / "sub" / "d.py").write_text("import pkg.sub\n")
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import import_cycles
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    g = import_cycles.graph(pkg)
    assert g["pkg"] == {"pkg.a"} and g["pkg.a"] == {"pkg.b"} and g["pkg.b"] == {"pkg.a"}
    assert g["pkg.sub.c"] == {"pkg.a", "pkg.sub.d"} and g["pkg.sub.d"] == {"pkg.sub"}
    assert import_cycles.cycles(g) == [["pkg.a", "pkg.b"]]
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "import_cycles.py"), str(pkg)],
                         capture_output=True, text=True)
    assert out.returncode == 1 and "pkg.a -> pkg.b" in out.stdout and "pkg.b -> pkg.a" in out.stdout


def test_no_module_over_500_lines():
    long = {str(f.relative_to(ROOT)): n for top in ("lada", "pipeline") for f in sorted((ROOT / top).rglob("*.py"))
            if (n := len(f.read_text().splitlines())) > MAX_LINES}
    print("\n".join(f"{p}: {n} lines" for p, n in long.items()))
    assert long == {}, long
