"""Build the web page's scripts (``service/web`` -> ``service/static/build``) with npm.

``meshgen serve`` calls :func:`ensure_built` so that a source checkout with Node.js serves a
current page; without npm (or in an installed package without the sources) it does nothing and
the page says how to build.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
from pathlib import Path

__all__ = ["WEB_DIR", "BUILD_FILE", "ensure_built", "needs_build"]

log = logging.getLogger(__name__)

WEB_DIR = Path(__file__).resolve().parent / "web"
BUILD_FILE = Path(__file__).resolve().parent / "static" / "build" / "app.js"


def needs_build() -> bool:
    """The sources are here and the bundle is missing or older than one of them."""
    if not (WEB_DIR / "package.json").is_file():
        return False
    if not BUILD_FILE.is_file():
        return True
    built = BUILD_FILE.stat().st_mtime
    sources = [WEB_DIR / "package-lock.json", *(WEB_DIR / "src").rglob("*")]
    sources += sorted((WEB_DIR.parents[1] / "examples").glob("*.json"))
    return any(p.is_file() and p.stat().st_mtime > built for p in sources)


def ensure_built(timeout: float = 300) -> bool:
    """Run ``npm ci`` (when ``node_modules`` is missing) and ``npm run build`` if needed.
    Returns whether a current bundle exists afterwards; failures are logged, never raised."""
    if not needs_build():
        return BUILD_FILE.is_file()
    npm = shutil.which("npm")
    if npm is None:
        log.warning("the web page is not built and npm is not installed: see README, 'Web page'")
        return BUILD_FILE.is_file()
    steps = [] if (WEB_DIR / "node_modules").is_dir() else [[npm, "ci", "--no-audit", "--no-fund"]]
    steps.append([npm, "run", "build"])
    for cmd in steps:
        log.info("building the web page: %s", " ".join(cmd[1:]))
        try:
            subprocess.run(cmd, cwd=WEB_DIR, check=True, timeout=timeout, capture_output=True)
        except (OSError, subprocess.SubprocessError) as exc:
            out = getattr(exc, "stderr", b"") or b""
            log.warning("building the web page failed: %s %s", exc, out.decode(errors="replace"))
            return BUILD_FILE.is_file()
    return BUILD_FILE.is_file()
