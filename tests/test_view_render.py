"""``ncs view --png``: every tab of a recording rendered by a headless Rerun viewer.

These tests need a Vulkan driver (a GPU's, or Mesa's software one: ``apt-get install
mesa-vulkan-drivers libvulkan1``, which ``.ci/run`` installs); without one they are skipped,
saying so. No display server is needed: the viewer runs ``--headless``. What is checked is
what a person would see: one PNG per tab at the size asked for, tabs that differ from each
other, not a black or an empty picture, views that report no problem, and a clear error when
the viewer cannot render.
"""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pytest

from ncs import cli
from ncs.viz.render import RenderUnavailable, render_tabs

ROOT = Path(__file__).resolve().parents[1]
SIZE = (1280, 800)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("render")
    text = (ROOT / "scenarios" / "round-robin.toml").read_text(encoding="utf-8")
    scen = d / "rr-lossy.toml"
    scen.write_text(text.replace("[channel]\n", "[channel]\ndrop_probability = 0.2\n", 1))
    out = d / "rr-lossy.mcap"
    argv = ["simulate", str(scen), "--ticks", "24", "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 0
    return out


@pytest.fixture(scope="module")
def rendered(recording, tmp_path_factory):
    try:
        return render_tabs(recording, tmp_path_factory.mktemp("png"), size=SIZE)
    except RenderUnavailable as exc:
        pytest.skip(f"no headless Rerun rendering here: {exc}")


def _pixels(path: Path) -> np.ndarray:
    from PIL import Image  # matplotlib's dependency

    with Image.open(io.BytesIO(path.read_bytes())) as im:
        return np.asarray(im.convert("RGB"), dtype=np.int16)


def test_every_tab_is_a_picture_of_its_own(rendered):
    assert rendered.tabs == ["overview", "loop-a", "loop-b", "loop-c"]
    assert [p.name for p in rendered.pngs] == [f"rr-lossy-{t}.png" for t in rendered.tabs]
    images = [_pixels(p) for p in rendered.pngs]
    for path, im in zip(rendered.pngs, images, strict=True):
        assert im.shape[:2] == (SIZE[1], SIZE[0]), path
        bright = (im.max(axis=2) > 60).mean()
        assert 0.01 < bright < 0.6, (path, bright)  # drawn on, not black, not blank
        assert len(np.unique(im.reshape(-1, 3), axis=0)) > 50, path  # lines and text
    for i in range(len(images)):
        for j in range(i + 1, len(images)):
            differ = (np.abs(images[i] - images[j]).max(axis=2) > 30).mean()
            assert differ > 0.02, (rendered.tabs[i], rendered.tabs[j], differ)
    assert rendered.reports == {}


def test_the_fsclf_markers_are_painted(rendered):
    """A loop tab shows green (held) and red (not held) markers; the overview neither
    (a loop's colour is never pure green or red)."""

    def count(im: np.ndarray, rgb: tuple[int, int, int]) -> int:
        return int((np.abs(im - np.array(rgb)).max(axis=2) < 12).sum())

    from ncs.viz.style import GREEN, RED

    overview, *loops = [_pixels(p) for p in rendered.pngs]
    assert count(overview, GREEN) == 0
    assert sum(count(im, GREEN) > 20 for im in loops) >= 1
    assert sum(count(im, RED) > 20 for im in loops) >= 1


def test_command_renders_an_rrd_too(recording, rendered, tmp_path, capsys):
    rrd = tmp_path / "rr.rrd"
    assert cli.main(["view", str(recording), "--save", str(rrd)]) == 0
    out = tmp_path / "png"
    assert cli.main(["view", str(rrd), "--png", str(out), "--size", "1280x800"]) == 0
    said = capsys.readouterr().out
    assert "4 tabs rendered" in said
    assert sorted(p.name for p in out.iterdir()) == sorted(f"rr-{t}.png" for t in rendered.tabs)


def test_without_vulkan_the_error_says_what_to_install(recording, rendered, tmp_path, monkeypatch):
    monkeypatch.setenv("VK_ICD_FILENAMES", str(tmp_path / "no-such-driver.json"))
    monkeypatch.setenv("VK_DRIVER_FILES", str(tmp_path / "no-such-driver.json"))
    with pytest.raises(RenderUnavailable, match="mesa-vulkan-drivers libvulkan1"):
        render_tabs(recording, tmp_path / "png", size=SIZE)
    assert not list((tmp_path / "png").glob("*.png"))


def test_command_errors(recording, tmp_path, capsys):
    assert cli.main(["view", str(tmp_path / "none.mcap"), "--png", str(tmp_path)]) == 2
    with pytest.raises(SystemExit) as exc:
        cli.main(["view", str(recording), "--png", str(tmp_path), "--size", "10x10"])
    assert exc.value.code == 2


def _processes_with(arg: str) -> list[int]:
    """Pids whose command line has ``arg`` as one of its arguments."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                argv = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if arg.encode() in argv:
                found.append(int(d.name))
    return found


def test_closing_the_headless_viewer_leaves_no_process():
    """The ``rerun`` on PATH is a wrapper that starts the viewer binary as its child: closing
    must end both (a TERM to the wrapper alone left two viewers running per test run)."""
    from ncs.viz.render import HeadlessViewer

    try:
        viewer = HeadlessViewer(SIZE)
    except RenderUnavailable as exc:
        pytest.skip(f"no headless Rerun viewer here: {exc}")
    port = str(viewer.port)
    assert len(_processes_with(port)) >= 1
    viewer.close()
    # close() returns once the wrapper is reaped and the group was sent SIGKILL: a killed
    # process is gone from /proc once its parent (init, for the orphan) reaps it
    deadline = time.monotonic() + 10
    while _processes_with(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _processes_with(port)
