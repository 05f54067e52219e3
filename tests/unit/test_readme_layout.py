"""README's Layout section matches the tree: every module of saar_mj is named in the bullet of its
folder, and every module a bullet names exists."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def layout_bullets(readme: str) -> dict[str, set[str]]:
    """folder ('saar_mj/', 'saar_mj/sim/', ...) -> the module file names its bullets name."""
    section = readme.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    named: dict[str, set[str]] = {}
    for bullet in re.split(r"\n- ", section)[1:]:
        head = re.match(r"`(saar_mj/(?:\w+/)?)", bullet)
        if head is None:
            continue
        folder = head.group(1)
        names = {Path(m).name for m in re.findall(r"`((?:saar_mj/)?(?:\w+/)?\w+\.py)`", bullet)}
        named.setdefault(folder, set()).update(names)
    return named


def modules(package: Path) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for path in package.rglob("*.py"):
        if path.name != "__init__.py":
            folder = path.parent.relative_to(package.parent).as_posix() + "/"
            found.setdefault(folder, set()).add(path.name)
    return found


def test_the_layout_section_names_every_module_and_no_other():
    named = layout_bullets((ROOT / "README.md").read_text())
    found = modules(ROOT / "saar_mj")
    missing = {f: sorted(names - named.get(f, set())) for f, names in found.items() if names - named.get(f, set())}
    stale = {f: sorted(names - found.get(f, set())) for f, names in named.items() if names - found.get(f, set())}
    assert missing == {}, f"modules the README's Layout section does not name (folder: files): {missing}"
    assert stale == {}, f"modules the README's Layout section names that do not exist: {stale}"


def test_a_module_left_out_is_seen(tmp_path):
    readme = "# x\n\n## Layout\n\n- `saar_mj/a.py` (one), `b.py` (two)\n- `saar_mj/sub/`: `c.py` (three)\n\n## Next\n"
    assert layout_bullets(readme) == {"saar_mj/": {"a.py", "b.py"}, "saar_mj/sub/": {"c.py"}}
    pkg = tmp_path / "saar_mj"
    (pkg / "sub").mkdir(parents=True)
    for name in ("a.py", "b.py", "sub/c.py", "sub/d.py", "sub/__init__.py"):
        (pkg / name).write_text("")
    assert modules(pkg) == {"saar_mj/": {"a.py", "b.py"}, "saar_mj/sub/": {"c.py", "d.py"}}
