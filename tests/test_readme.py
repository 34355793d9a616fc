"""The README's examples run as written, and the README's two commands are the CI's."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README, flags=re.S)


def run_block(marker: str) -> dict:
    """Execute the one README python block that contains ``marker``; return its names."""
    blocks = [b for b in python_blocks() if marker in b]
    assert len(blocks) == 1, f"{len(blocks)} README python blocks contain {marker!r}"
    scope: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)  # noqa: S102 - the README's own example
    return scope


def test_library_example_runs_on_the_bundled_sample() -> None:
    s = run_block("cg.open_sequence(")
    kp, desc, result, seq = s["kp"], s["desc"], s["result"], s["seq"]
    assert 0 < len(kp) <= 1024 and len(s["eips"].xyz) > 0
    assert desc.values.shape == (len(kp), 60) and desc.values.dtype == np.float32
    assert result.poses.shape == (len(seq), 4, 4) == result.poses_f2f.shape
    # The run tracks the sample's motion: its ATE is a small part of that of standing still.
    still = s["cg"].evaluate(seq.gt_poses, np.repeat(np.eye(4)[None], len(seq), axis=0)).ate_m
    assert s["metrics"].ate_m < 0.1 * still
    # The backward update keeps the first pose and ends on the refined one (eq. 9-14).
    np.testing.assert_allclose(s["updated"][0], result.poses_f2f[0], atol=1e-12)
    np.testing.assert_allclose(s["updated"][-1], result.poses[3], atol=1e-9)


def test_posegraph_example_runs_and_closes_the_hexagon() -> None:
    s = run_block("solver=\"isam2\"")
    poses, cov = s["poses"], s["cov"]
    assert poses.shape == (6, 4, 4) and cov.shape == (6, 6)
    # Six 60-degree steps of 2 m close a hexagon: the loop edge agrees with the chain.
    np.testing.assert_allclose(np.linalg.inv(poses[5]) @ poses[0], s["step"], atol=1e-6)
    assert np.all(np.diag(cov) > 0)


def test_ci_runs_the_readme_test_command() -> None:
    commands = re.findall(r"```bash\n(.*?)```", README, flags=re.S)[0].strip().splitlines()
    assert len(commands) == 2
    assert commands[1].strip() in (ROOT / ".ci" / "run").read_text()


HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
SESSION = re.compile(r"\b(this|previous|last) session\b|\btoday\b", flags=re.I)


def front_texts() -> dict[str, str]:
    """The README, the changelog and every page under docs/."""
    paths = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return {str(p.relative_to(ROOT)): p.read_text() for p in paths if p.is_file()}


def prose(markdown: str) -> str:
    """The page without its fenced code blocks."""
    return re.sub(r"^```.*?^```", "", markdown, flags=re.S | re.M)


def heading_anchors(markdown: str) -> set[str]:
    """GitHub's anchors of a page's headings: lower case, punctuation dropped, spaces to hyphens."""
    heads = re.findall(r"^#+ (.+)$", prose(markdown), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in heads}


def test_readme_is_a_front_page() -> None:
    assert len(README.splitlines()) <= 200


def test_no_commit_hashes_or_session_talk() -> None:
    texts = front_texts()
    assert {"README.md", "CHANGELOG.md", "docs/results.md"} <= set(texts)
    for name, text in texts.items():
        assert not HASH.findall(text), f"{name}: commit hashes {HASH.findall(text)}"
        assert not SESSION.search(text), f"{name}: {SESSION.search(text).group(0)!r}"


def test_links_resolve() -> None:
    """Every relative link of the README and docs/ names a file that exists, and an anchor into a
    page names one of its headings."""
    for name, text in front_texts().items():
        base = (ROOT / name).parent
        for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)", prose(text)):
            if target.startswith("http"):
                continue
            page = (base / target) if target else ROOT / name
            assert page.exists(), f"{name} links to a missing {target}"
            if anchor and page.suffix == ".md":
                assert anchor in heading_anchors(page.read_text()), f"{name}: no heading #{anchor} in {target}"
