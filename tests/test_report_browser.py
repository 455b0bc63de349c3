"""The demo's report.html in a real headless browser (skipped where none is installed).

Set ``GANLOC_BROWSER`` to a Chromium / Chrome binary, or have one on the PATH.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import ganloc, last_dir

_CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable",
               "chrome", "headless_shell")


def _browser() -> str | None:
    env = os.environ.get("GANLOC_BROWSER")
    if env:
        return env
    for name in _CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


def page_widths(browser: str, html: Path, width: int = 1280) -> tuple[int, int]:
    """(document scroll width, viewport width) of ``html`` rendered at ``width`` pixels."""
    probe = html.with_name("probe-" + html.name)
    text = html.read_text(encoding="utf-8")
    script = ("<script>window.addEventListener('load', () => { document.title = "
              "'W' + document.documentElement.scrollWidth + 'x' + window.innerWidth; "
              "});</script>")
    probe.write_text(text.replace("</body>", script + "</body>"), encoding="utf-8")
    out = subprocess.run([browser, "--headless", "--disable-gpu", "--no-sandbox",
                          f"--window-size={width},900", "--virtual-time-budget=5000",
                          "--dump-dom", probe.as_uri()],
                         capture_output=True, text=True, timeout=120)
    m = re.search(r"<title>W(\d+)x(\d+)</title>", out.stdout)
    assert m, out.stderr[-2000:]
    return int(m.group(1)), int(m.group(2))


@pytest.mark.skipif(_browser() is None, reason="no headless Chromium / Chrome installed")
def test_report_has_no_horizontal_overflow_in_a_browser(tmp_path):
    browser = _browser()
    assert browser is not None
    r = ganloc("demo", "--preset", "tiny", "--runs-root", str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    run_dir = last_dir(r)
    for width in (1280, 800):
        scroll, view = page_widths(browser, run_dir / "report.html", width)
        assert scroll <= view, f"report.html scrolls sideways at {width} px ({scroll} > {view})"
    subprocess.run([browser, "--headless", "--disable-gpu", "--no-sandbox",
                    "--window-size=1280,2400", f"--screenshot={tmp_path / 'report.png'}",
                    (run_dir / "report.html").as_uri()], capture_output=True, timeout=120)
