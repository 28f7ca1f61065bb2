"""What the browser tests share: Debian's chromium (driven by Playwright through the ``browser``
and ``page`` fixtures of ``tests/system/conftest.py``) and the check that a replay has drawn
both runs (pixels, not the DOM).

Importing this module skips the importing test module where chromium is missing."""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
if not os.path.exists(CHROMIUM):
    pytest.skip(f"{CHROMIUM} is missing: install Debian's chromium package "
                "(scripts/test.sh does it)", allow_module_level=True)

from PIL import Image  # noqa: E402  (after the skip: only needed with a browser)
from playwright.sync_api import Page  # noqa: E402

__all__ = ["CHROMIUM", "ARTIFACTS", "ROOT", "LAUNCH_ARGS", "VIEWPORT", "drawn", "replay_pixels",
           "wait_drawn"]

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
LAUNCH_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1200, "height": 1000}


def replay_pixels(png: bytes) -> np.ndarray:
    """A replay's screenshot as ``(H, W, 3)`` int, above the player's bar."""
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return img[: int(img.shape[0] * 0.9)]


def drawn(png: bytes) -> bool:
    """Run A's blue parts on the left half and run B's orange parts on the right half."""
    img = replay_pixels(png)
    w = img.shape[1]
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    blue = (b > 110) & (b > r + 50) & (b > g + 20)
    orange = (r > 130) & (r > g + 40) & (g > b + 10)
    return bool(blue[:, : w // 2].sum() > 40 and orange[:, w // 2:].sum() > 40
                and img.std() > 10)


def wait_drawn(page: Page, timeout: float = 30.0) -> tuple[float, float, bytes]:
    """Poll screenshots of the replay until it has drawn; returns (time.monotonic() when the
    screenshot that shows it was asked for, and when it came back, png)."""
    deadline = time.monotonic() + timeout
    while True:
        asked = time.monotonic()
        png = page.locator("#replay").screenshot()
        now = time.monotonic()
        if drawn(png):
            return asked, now, png
        if now > deadline:
            ARTIFACTS.mkdir(exist_ok=True)
            (ARTIFACTS / "not-drawn.png").write_bytes(png)
            raise AssertionError("the replay did not draw (see test-artifacts/not-drawn.png)")
        page.wait_for_timeout(30)
