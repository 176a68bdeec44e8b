"""docs/guide/ and the README's walkthrough: every command in a ``bash`` block runs, as
written, in page order.

Each page runs in its own temporary folder (the commands' ``out/...`` paths land there) with
the checkout's ``assets/`` beside it, this interpreter's ``bin/`` first on ``PATH`` (so
``headrecon`` and ``python`` are the checkout's) and the tests' cache directory (the
converted face networks) as ``$HEADRECON_CACHE``. Pages that use ``$FACEX`` (ICT-FaceKit's
``FaceXModel/`` folder) or ``$PHOTO`` (a photo) get them from ../shared/data.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
GUIDE = REPO / "docs" / "guide"
PAGES = sorted(GUIDE.glob("*.md"))
BLOCK = re.compile(r"^```bash\n(.*?)^```", re.S | re.M)
MAX_LINES = 150
#: A page whose commands take minutes says so in a comment; its test is marked slow.
SLOW = "<!-- guide-test: slow"


README_WALKTHROUGH = "## Your own photo"


def page_text(page: Path) -> str:
    """The page's text; for the README only its walkthrough section."""
    text = page.read_text(encoding="utf-8")
    if page.name == "README.md" and page.parent == REPO:
        start = text.index(README_WALKTHROUGH)
        end = text.find("\n## ", start + 1)
        text = text[start:end if end > 0 else None]
    return text


def bash_blocks(page: Path) -> list[str]:
    return BLOCK.findall(page_text(page))


def test_every_page_is_short_and_linked_from_the_index():
    index = (GUIDE / "README.md").read_text(encoding="utf-8")
    for page in PAGES:
        n = len(page.read_text(encoding="utf-8").splitlines())
        assert n <= MAX_LINES, f"{page.name}: {n} lines (the guide keeps pages <= {MAX_LINES})"
        if page.name != "README.md":
            assert f"({page.name})" in index, f"{page.name} is not linked from docs/guide/README.md"


def _param(page: Path):
    marks = [pytest.mark.slow] if SLOW in page.read_text(encoding="utf-8") else []
    return pytest.param(page, marks=marks, id=f"{page.parent.name}/{page.stem}")


@pytest.mark.parametrize("page", [_param(p) for p in [*PAGES, REPO / "README.md"]
                                  if bash_blocks(p)])
def test_guide_commands_run_as_written(page, tmp_path, request, landmark_cache):
    blocks = bash_blocks(page)
    script = "\n".join(blocks)
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["HEADRECON_CACHE"] = str(landmark_cache)
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    if "$FACEX" in script:
        env["FACEX"] = str(request.getfixturevalue("ict_dir"))
    if "$PHOTO" in script:
        frl = request.getfixturevalue("frl_dir")
        env["PHOTO"] = str(sorted((frl / "neutral_front").glob("*.jpg"))[0])
    (tmp_path / "assets").symlink_to(REPO / "assets")
    for i, block in enumerate(blocks):
        proc = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, (
            f"{page.name}, bash block {i + 1} failed ({proc.returncode}):\n{block}\n"
            f"--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}")
