"""The web page in a real browser: Playwright drives Debian's headless Chromium against a real
``meshgen serve`` (embedded Redis, a worker). Skipped when Playwright or Chromium is missing.
Screenshots of each state go to ``$MESHGEN_TEST_ARTIFACTS`` (default ``test-artifacts/``)."""

from __future__ import annotations

import os
import shutil
import struct
import time
from pathlib import Path

import meshio
import numpy as np
import pytest

from tests.service.conftest import serve_env, start_serve, wait_ready
from tests.svc_helpers import ROOT, stop
from worker.embedded import free_port

pytestmark = pytest.mark.browser

ARTIFACTS = Path(os.environ.get("MESHGEN_TEST_ARTIFACTS", ROOT / "test-artifacts")) / "browser"
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium installed (apt-get install chromium)")
    if not (ROOT / "service" / "static" / "build" / "app.js").is_file():
        pytest.skip("the page's scripts are not built (cd service/web && npm ci && npm run build)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def local_url(tmp_path_factory):
    """``meshgen serve`` as a user starts it: embedded Redis, no API keys, one worker."""
    env = serve_env(tmp_path_factory.mktemp("page") / "data", None)
    port = free_port()
    proc = start_serve(env, port, workers=1)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc)
        yield url
    finally:
        proc.send_signal(2)
        try:
            proc.wait(30)
        except Exception:  # noqa: BLE001 - stop it hard
            stop([proc])


@pytest.fixture
def page(browser, request):
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    ctx.close()
    assert not errors, f"the page raised: {errors}"


def shot(page, name: str, selector: str | None = None) -> np.ndarray:
    """Save a screenshot as an artifact and return its pixels (h, w, 3) uint8."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    target = page.locator(selector) if selector else page
    png = target.screenshot(path=str(ARTIFACTS / f"{name}.png"))
    return _png_pixels(png)


def _png_pixels(png: bytes) -> np.ndarray:
    """Decode an 8-bit RGB(A) PNG (what Chromium writes) without an imaging library."""
    import zlib

    pos, chunks, width, height, ctype = 8, [], 0, 0, 6
    while pos < len(png):
        (length,) = struct.unpack(">I", png[pos : pos + 4])
        kind = png[pos + 4 : pos + 8]
        data = png[pos + 8 : pos + 8 + length]
        if kind == b"IHDR":
            width, height, depth, ctype = struct.unpack(">IIBB", data[:10])
            assert depth == 8
        elif kind == b"IDAT":
            chunks.append(data)
        pos += 12 + length
    channels = {2: 3, 6: 4}[ctype]
    raw = zlib.decompress(b"".join(chunks))
    stride = width * channels
    out = np.zeros((height, stride), dtype=np.int64)
    prev = np.zeros(stride, dtype=np.int64)
    for y in range(height):
        f = raw[y * (stride + 1)]
        line = np.frombuffer(raw, np.uint8, stride, y * (stride + 1) + 1).astype(np.int64)
        if f == 0:
            cur = line
        elif f == 2:
            cur = (line + prev) % 256
        else:
            cur = np.zeros(stride, dtype=np.int64)
            for x in range(stride):
                a = cur[x - channels] if x >= channels else 0
                b = prev[x]
                c = prev[x - channels] if x >= channels else 0
                if f == 1:
                    pred = a
                elif f == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[x] = (line[x] + pred) % 256
        out[y] = cur
        prev = cur
    return out.reshape(height, width, channels)[:, :, :3].astype(np.uint8)


def ink(pixels: np.ndarray) -> float:
    """Share of pixels that are not (near) white."""
    return float((pixels.min(axis=2) < 235).mean())


def changed(a: np.ndarray, b: np.ndarray) -> float:
    return float((np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 24).mean())


def run_example(page, url: str, example: str, *, name: str, timeout_s: float):
    """Open the page, submit a gallery example, follow it to the end; returns the progress
    fractions the page showed while it ran."""
    page.goto(url)
    page.wait_for_selector("body.ready")
    page.select_option("#gallery", example)
    page.wait_for_selector("#estimate.ok", timeout=30_000)
    shot(page, f"{name}-1-submit")
    page.click("#submit-btn")
    return follow(page, name, timeout_s)


def follow(page, name: str, timeout_s: float) -> list[float]:
    """Follow the submitted job to its end, with screenshots; the progress fractions seen."""
    page.wait_for_selector("#detail:not([hidden])")
    seen, shot_running = [], False
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = page.text_content("#d-state")
        seen.append(float(page.eval_on_selector("#d-progress", "e => e.value")))
        if state == "running" and not shot_running and seen[-1] > 0:
            shot(page, f"{name}-2-running")
            shot_running = True
        if state in ("succeeded", "failed", "canceled"):
            break
        time.sleep(0.2)
    assert page.text_content("#d-state") == "succeeded", page.text_content("#d-error")
    page.wait_for_function("Number(document.querySelector('#viewer').dataset.triangles) > 0")
    page.wait_for_function("Number(document.querySelector('#histogram').dataset.drawn) > 0")
    return seen


def inspect_and_download(page, name: str, tmp_path: Path):
    page.locator("#viewer").scroll_into_view_if_needed()
    time.sleep(0.3)
    first = shot(page, f"{name}-3-viewer", "#viewer")
    assert ink(first) > 0.02, "the viewer shows the mesh"
    page.focus("#viewer")
    for key in ("ArrowUp", "ArrowUp", "ArrowUp", "ArrowRight"):  # the torus is round about z
        page.keyboard.press(key)
    rotated = shot(page, f"{name}-4-rotated", "#viewer")
    assert changed(first, rotated) > 0.01, "rotating changes the picture"
    page.keyboard.press("r")
    assert changed(first, shot(page, f"{name}-4b-reset", "#viewer")) < 0.01, "reset view"
    page.select_option("#color-by", "quality")
    assert "dihedral" in page.text_content("#legend")
    by_quality = shot(page, f"{name}-5-quality", "#viewer")
    assert changed(first, by_quality) > 0.01
    page.select_option("#color-by", "tag")
    assert page.locator("#legend li").count() >= 1
    page.check("#clip-on")
    page.wait_for_function("Number(document.querySelector('#viewer').dataset.cutTets) > 0")
    clipped = shot(page, f"{name}-6-clipped", "#viewer")
    assert changed(first, clipped) > 0.01, "the clipping plane changes the picture"
    hist = shot(page, f"{name}-7-histogram", "#histogram")
    assert ink(hist) > 0.01
    page.check("#hist-log")
    assert page.get_attribute("#histogram", "data-scale") == "log"
    assert page.locator("#report-table tr").count() >= 10
    shot(page, f"{name}-8-page")
    with page.expect_download() as dl:
        page.click("#download-list button[data-download$='.vtu']")
    path = tmp_path / dl.value.suggested_filename
    dl.value.save_as(path)
    mesh = meshio.read(path)
    assert len(mesh.cells_dict["tetra"]) > 0 and len(mesh.cells_dict["triangle"]) > 0
    with page.expect_download() as dl:
        page.click("#download-list button[data-download$='.job.json']")
    job = dl.value.path().read_text()
    assert '"domain"' in job


def test_submit_watch_inspect_download(page, local_url, tmp_path):
    """The torus from the gallery, end to end (a few seconds of meshing)."""
    seen = run_example(page, local_url, "torus", name="torus", timeout_s=90)
    assert len(set(seen)) >= 2, f"progress moved: {seen}"
    inspect_and_download(page, "torus", tmp_path)


@pytest.mark.slow
def test_d2_from_the_gallery(page, local_url, tmp_path):
    """Issue 4's acceptance run: D2 from the gallery (about a minute of meshing)."""
    seen = run_example(page, local_url, "D2", name="D2", timeout_s=240)
    running = [f for f in seen if 0 < f < 1]
    assert len(set(running)) >= 2, f"progress moved while it ran: {seen}"
    assert seen == sorted(seen)
    inspect_and_download(page, "D2", tmp_path)


def test_invalid_job_shows_its_error_next_to_the_field(page, local_url):
    page.goto(local_url)
    page.wait_for_selector("body.ready")
    page.fill("#f-h", "-1")
    page.wait_for_function("document.querySelector('#err-sizing-h').textContent.length > 0")
    assert "sizing.h" in page.text_content("#editor-errors")
    assert page.is_visible("#err-sizing-h")
    shot(page, "invalid-field")
    page.fill("#f-h", "0.3")
    page.wait_for_selector("#estimate.ok")
    assert page.text_content("#err-sizing-h") == ""


def test_upload_an_stl_and_mesh_it(page, local_url, tmp_path):
    """An STL soup uploaded in the page becomes the job's domain and is meshed: progress, the
    viewer, the histogram, a download meshio reads. A wrong type is refused in the page."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(0)
    ball = rng.normal(size=(300, 3))
    ball /= np.linalg.norm(ball, axis=1)[:, None]
    solid = meshio.Mesh(ball, [("triangle", ConvexHull(ball).simplices)])
    stl = tmp_path / "ball.stl"
    meshio.write(stl, solid, binary=True)
    page.goto(local_url)
    page.wait_for_selector("body.ready")
    bad = tmp_path / "notes.txt"
    bad.write_text("x")
    page.set_input_files("#file", str(bad))
    page.wait_for_function("document.querySelector('#upload-status').textContent.includes('.txt')")
    page.set_input_files("#file", str(stl))
    page.wait_for_selector("#upload-status.ok")
    assert '"upload": "up_' in page.input_value("#editor")
    page.fill("#f-h", "0.5")
    page.fill("#f-max-iterations", "40")
    page.wait_for_selector("#estimate.ok", timeout=30_000)
    shot(page, "upload-1-submit")
    page.click("#submit-btn")
    follow(page, "upload", timeout_s=240)
    page.locator("#viewer").scroll_into_view_if_needed()
    assert ink(shot(page, "upload-3-viewer", "#viewer")) > 0.02, "the viewer shows the mesh"
    with page.expect_download() as dl:
        page.click("#download-list button[data-download$='.vtu']")
    path = tmp_path / dl.value.suggested_filename
    dl.value.save_as(path)
    assert len(meshio.read(path).cells_dict["tetra"]) > 50


def test_api_key_entered_by_the_user(browser, stack):
    """On a server with keys the page asks for one, and works once it is entered."""
    ctx = browser.new_context(viewport={"width": 390, "height": 844})  # a narrow screen too
    try:
        pg = ctx.new_page()
        pg.goto(stack.url)
        pg.wait_for_selector("body.ready")
        pg.wait_for_selector("#key-status.bad")
        pg.fill("#api-key", stack.keys["acme"])
        pg.click("#key-form button[type=submit]")
        pg.wait_for_selector("#estimate.ok")
        assert "stored key" in pg.text_content("#key-status")
        width = pg.evaluate("document.documentElement.scrollWidth")
        assert width <= 390, "no horizontal scrolling on a narrow screen"
        shot(pg, "narrow-with-key")
    finally:
        ctx.close()
