"""A live view's page in a headless system Chromium, driven by selenium and chromedriver: what the browser test,
``benchmarks/bench_loop.py --view`` and the screenshot in ``docs/`` use.

It drives the system's browser (Debian's ``chromium`` and ``chromium-driver``: :data:`CHROMIUM`,
:data:`CHROMEDRIVER`); it never downloads one (selenium's own driver manager is bypassed by naming the driver).
The browser runs at ``nice`` :data:`NICE` by default: on the robot PC a browser competes with the control loop
for the CPU (WebGL without a GPU renders in software), so it gets what the loop leaves.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from pathlib import Path
from typing import Any

from ippo_ctrl.exceptions import ConfigurationError

#: The system browser and its driver (Debian's packages ``chromium`` and ``chromium-driver``).
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
#: The browser's niceness (it and the driver start with it).
NICE = 19


def chromium_missing() -> str:
    """Why a headless page cannot open here ('' when it can): no chromium, no chromedriver, or no selenium."""
    browser = CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")
    driver = CHROMEDRIVER if os.path.exists(CHROMEDRIVER) else shutil.which("chromedriver")
    if not browser:
        return "no chromium (apt-get install chromium chromium-driver)"
    if not driver:
        return "no chromedriver (apt-get install chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "no selenium (pip install 'ippo-ctrl[dev]')"
    return ""


#: Linux's prctl option that drops a capability from the bounding set, and the capability to raise priorities.
_PR_CAPBSET_DROP, _CAP_SYS_NICE = 24, 23


def _lower_priority(nice: int) -> None:
    """In the driver's process before it runs: add ``nice`` to its niceness, take Linux's idle scheduling class
    (``SCHED_IDLE``: it runs only when nothing else wants the CPU) and drop ``CAP_SYS_NICE`` (Chromium run as root
    raises its compositor's and renderer's priority above the control loop's otherwise)."""
    os.nice(nice)
    with contextlib.suppress(OSError, AttributeError):  # Linux only
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(_PR_CAPBSET_DROP, _CAP_SYS_NICE, 0, 0, 0)


class HeadlessPage:
    """``url`` open in a headless Chromium window of ``size`` (width, height) [pixels]; a context manager.

    Args:
        url: The page (a :class:`~ippo_ctrl.view.live.LiveView`'s :attr:`~ippo_ctrl.view.live.LiveView.url`).
        size: The window [pixels].
        nice: The browser's niceness (0: as this process).
    """

    def __init__(self, url: str, size: tuple[int, int] = (1024, 768), nice: int = NICE) -> None:
        missing = chromium_missing()
        if missing:
            raise ConfigurationError(f"cannot open a headless page: {missing}")
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        options = webdriver.ChromeOptions()
        options.binary_location = CHROMIUM if os.path.exists(CHROMIUM) else str(shutil.which("chromium"))
        for argument in (
            "--headless=new",
            "--no-sandbox",  # root in a container (CI)
            "--disable-dev-shm-usage",
            f"--window-size={size[0]},{size[1]}",
            "--use-angle=swiftshader",  # WebGL in software: no GPU here
            "--enable-unsafe-swiftshader",
            "--hide-scrollbars",
        ):
            options.add_argument(argument)
        driver = CHROMEDRIVER if os.path.exists(CHROMEDRIVER) else str(shutil.which("chromedriver"))
        popen: dict[str, Any] = {"preexec_fn": (lambda: _lower_priority(nice))} if nice else {}
        self.driver = webdriver.Chrome(service=Service(driver, popen_kw=popen), options=options)
        self.driver.set_page_load_timeout(180)  # a busy machine renders WebGL in software slowly
        self.driver.set_script_timeout(60)
        self.driver.get(url)

    def text(self) -> str:
        """The page's visible text (viser's panel: the scene tree's names, the status text)."""
        return str(self.driver.execute_script("return document.body.innerText"))

    def wait_for_text(self, *needles: str, timeout_s: float = 60.0) -> str:
        """Wait until the page's text holds every one of ``needles``; returns the text (or raises, with it)."""
        end = time.monotonic() + timeout_s
        text = ""
        from selenium.common.exceptions import TimeoutException

        while time.monotonic() < end:
            try:
                text = self.text()
            except TimeoutException:  # the page is busy (loading, rendering): ask again
                continue
            if all(n in text for n in needles):
                return text
            time.sleep(0.25)
        missing = [n for n in needles if n not in text]
        raise ConfigurationError(f"the page did not show {missing} within {timeout_s} s; it shows: {text[:2000]!r}")

    def canvas_ready(self) -> bool:
        """Whether the page has a canvas (viser draws the scene into one) of non-zero size."""
        return bool(
            self.driver.execute_script(
                "return Array.from(document.querySelectorAll('canvas')).some(c => c.width > 0 && c.height > 0);"
            )
        )

    def screenshot(self, path: str | os.PathLike[str] | None = None) -> bytes:
        """A PNG of the window (written to ``path`` if given)."""
        png = bytes(self.driver.get_screenshot_as_png())
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_bytes(png)
        return png

    def close(self) -> None:
        """Close the browser; idempotent."""
        driver, self.driver = getattr(self, "driver", None), None
        if driver is not None:
            driver.quit()

    def __enter__(self) -> HeadlessPage:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["CHROMEDRIVER", "CHROMIUM", "NICE", "HeadlessPage", "chromium_missing"]
