"""The live view in a real browser (issue 23's acceptance): a ControlLoop on the mock backend runs in real time
with the view, a headless system Chromium opens the page, the scene tree shows the robot, the ghost, the target
and the obstacles and the panel shows the status text; the screenshot is not blank; ``view.set_target`` moves the
controller's target while the loop runs.

Marked ``browser``; CI installs Debian's chromium and chromium-driver (``.ci/run``). Without them the test is
skipped here, and fails under CI (``CI`` set). ``IPPO_CTRL_VIEW_SCREENSHOT=docs/live_view.png`` also writes the
screenshot there (how ``docs/live_view.png`` was made).
"""

from __future__ import annotations

import io
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ippo_ctrl.control import Controller
from ippo_ctrl.hardware import ControlLoop, LoopConfig, MockBackend
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.view.headless import HeadlessPage, chromium_missing
from tests.hil_helpers import hybrid_controller, scene_on

pytestmark = pytest.mark.browser

pytest.importorskip("viser")
MISSING = chromium_missing()
if MISSING and os.environ.get("CI"):
    raise RuntimeError(f"CI must run the browser test, but {MISSING}")
if MISSING:
    pytest.skip(f"the browser test needs a system Chromium: {MISSING}", allow_module_level=True)

#: The scene tree's top-level nodes the page must show.
SCENE_NODES = ("/robot", "/ghost", "/target", "/obstacles", "/clearance", "/trail")


def pixel_spread(png: bytes) -> float:
    """Standard deviation of the screenshot's grey levels (0 for a blank page)."""
    from PIL import Image

    grey = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float)
    return float(grey.std())


def test_the_page_shows_the_scene_and_set_target_reaches_the_controller(tmp_path: Path) -> None:
    from ippo_ctrl.view.live import LiveView

    controller: Controller = hybrid_controller()
    scene = scene_on(controller)
    stop = threading.Event()
    # A loaded CI machine may miss deadlines: this test is about the view, so the loop tolerates them.
    config = LoopConfig(max_missed_in_row=1_000_000, max_stale_cycles=1_000_000)
    with LiveView(port=18500) as view, MockBackend(START_Q) as backend:
        loop = ControlLoop(controller, backend, config=config, view=view)
        runner = threading.Thread(
            target=lambda: loop.run(duration_s=600.0, until=lambda cycle: stop.is_set()), daemon=True
        )
        runner.start()
        try:
            with HeadlessPage(view.url, size=(1024, 720), nice=0) as page:  # a test of the view, not of timing
                page.wait_for_text("Connected", "status", timeout_s=180.0)
                _close_notifications(page)
                text = _wait_for_scene(page)
                assert "status" in text
                assert page.canvas_ready()
                state = view.query()
                assert {f"/obstacles/{i}" for i in range(len(scene.obstacles))} <= set(state["names"])
                assert state["clients"] >= 1 and state["frames"] >= 1
                _toggle_settings(page)  # back to the panel with the status text
                page.wait_for_text("active constraints", timeout_s=30.0)
                time.sleep(2.0)  # a few more frames: the arm moves toward the target
                png = page.screenshot(tmp_path / "live_view.png")
                assert pixel_spread(png) > 5.0, "the screenshot is blank"

                new = scene.target + np.array([0.05, 0.15, 0.1])
                view.set_target(new)
                end = time.monotonic() + 10.0
                while time.monotonic() < end and not np.allclose(controller.target, new):  # type: ignore[arg-type]
                    time.sleep(0.02)
                np.testing.assert_allclose(controller.target, new)  # type: ignore[arg-type]
                wanted = os.environ.get("IPPO_CTRL_VIEW_SCREENSHOT")
                if wanted:  # the arm on its way to the new target
                    time.sleep(0.6)
                    page.screenshot(wanted)
                assert loop.running, f"the loop ended early: {loop.result}"
        finally:
            stop.set()
            runner.join(30.0)
    assert loop.result is not None and loop.result.outcome == "until", loop.result


def _close_notifications(page: HeadlessPage) -> None:
    """Dismiss viser's "software WebGL" notice (it covers a corner of the screenshot)."""
    page.driver.execute_script(
        "document.querySelectorAll('.mantine-Notification-root button').forEach(b => b.click());"
    )


def _toggle_settings(page: HeadlessPage) -> None:
    """Click viser's settings icon (the last icon of the panel's header): its settings hold the scene tree."""
    page.driver.execute_script(
        "const icons = document.querySelectorAll('.mantine-ActionIcon-root');"
        "if (icons.length >= 2) icons[icons.length - 1].click();"
    )


def _wait_for_scene(page: HeadlessPage, timeout_s: float = 240.0) -> str:
    """Open viser's settings, which hold the scene tree (the panel shows the GUI otherwise), until the page
    shows every one of :data:`SCENE_NODES` and the status text; a busy page may drop the settings view or fill
    the tree late, so it is opened again whenever it is gone. Returns the page's text."""
    end = time.monotonic() + timeout_s
    text = ""
    while time.monotonic() < end:
        text = page.wait_for_text("Connected", timeout_s=60.0)
        if all(n in text for n in SCENE_NODES) and "active constraints" in text and "min clearance" in text:
            return text
        if "Scene tree" not in text:
            _toggle_settings(page)
        time.sleep(1.0)
    missing = [n for n in SCENE_NODES if n not in text]
    raise AssertionError(f"the page did not show {missing} within {timeout_s} s; it shows: {text[:1500]!r}")
