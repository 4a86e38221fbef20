"""The web page as the service serves it (no browser): the page and its assets with their
content types, the settings in its meta tag, the routes its script calls exist, the results
it reads (/volume, /description), and the package data a non-editable install ships."""

from __future__ import annotations

import html
import json
import re
import subprocess
import sys

import pytest

from service.webbuild import BUILD_FILE, WEB_DIR
from tests.conftest import SAMPLE
from tests.svc_helpers import ROOT


def _config(page: str) -> dict:
    m = re.search(r'<meta name="meshgen-config" content="([^"]*)">', page)
    assert m, "the page carries its settings in a meta tag"
    return json.loads(html.unescape(m.group(1)))


def test_page_and_assets_are_served(stack):
    with stack.client(None) as c:  # the page itself needs no key
        r = c.get("/")
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/html")
        assert r.headers["cache-control"] == "no-cache"
        cfg = _config(r.text)
        assert cfg["keys_required"] is True  # the stack has API keys
        assert cfg["formats"] == ["vtu", "msh", "mesh", "xdmf", "inp", "ply", "stl"]
        assert cfg["max_upload_bytes"] > 0 and "stl" in cfg["upload_types"]
        assert cfg["built"] is BUILD_FILE.is_file()
        assert 'id="build-missing"' in r.text and "npm run build" in r.text
        assets = re.findall(r'(?:href|src)="(/static/[^"]+)"', r.text)
        assert "/static/style.css" in assets and "/static/build/app.js" in assets
        css = c.get("/static/style.css")
        assert css.status_code == 200 and css.headers["content-type"].startswith("text/css")
        js = c.get("/static/build/app.js")
        if BUILD_FILE.is_file():
            assert js.status_code == 200
            assert "javascript" in js.headers["content-type"]
            assert len(js.content) == BUILD_FILE.stat().st_size
            lic = c.get("/static/build/three.LICENSE.txt")
            assert lic.status_code == 200 and "MIT" in lic.text
        else:
            assert js.status_code == 404
        assert c.get("/static/nothing.js").status_code == 404
        assert c.get("/static/../app.py").status_code == 404
        # the API is still behind its key
        assert c.get("/v1/jobs").status_code == 401


def _script_calls() -> set[tuple[str, str]]:
    """(method, path template) of every request the page's script makes (api.js is its only
    door to the service)."""
    src = (WEB_DIR / "src" / "api.js").read_text()
    calls = set()
    for method, path in re.findall(r'request\("([A-Z]+)",\s*[`"]([^`"]+)[`"]', src):
        path = path.split("?")[0]
        path = re.sub(r"\$\{enc\(id\)\}", "{job_id}", path)
        calls.add((method, path))
    return calls


def test_the_script_calls_only_routes_that_exist(stack):
    calls = _script_calls()
    assert len(calls) >= 10
    for name in ("main.js", "viewer.js", "histogram.js", "gallery.js"):
        text = (WEB_DIR / "src" / name).read_text()
        assert "fetch(" not in text and "/v1/" not in text, f"{name} talks to the API directly"
    with stack.client() as c:
        spec = c.get("/openapi.json").json()
    routes = {(m.upper(), p) for p, ops in spec["paths"].items() for m in ops}
    missing = calls - routes
    assert not missing, f"the page calls routes the API does not have: {missing}"


def test_volume_and_description_of_a_job(stack):
    job = dict(SAMPLE, options={"seed": 3})
    with stack.client() as c:
        created = c.post("/v1/jobs", json=job).json()
        done = c.get(f"/v1/jobs/{created['id']}", params={"wait": 60}).json()
        assert done["state"] == "succeeded", done
        report = c.get(f"/v1/jobs/{done['id']}/report").json()
        vol = c.get(f"/v1/jobs/{done['id']}/volume")
        assert vol.status_code == 200 and vol.headers["content-type"] == "application/json"
        doc = vol.json()
        assert len(doc["tets"]) == 4 * report["n_tets"]
        assert len(doc["positions"]) == 3 * report["n_vertices"]
        assert max(doc["tets"]) < report["n_vertices"]
        desc = c.get(f"/v1/jobs/{done['id']}/description")
        assert desc.status_code == 200
        assert "attachment" in desc.headers["content-disposition"]
        stored = desc.json()
        assert stored["domain"] == job["domain"] and stored["options"]["seed"] == 3
        # the stored description validates and gives the same estimate
        again = c.post("/v1/jobs:validate", json=stored).json()
        assert again["estimate"] == done["estimate"]
    with stack.client("globex") as other:  # another tenant sees neither
        assert other.get(f"/v1/jobs/{done['id']}/volume").status_code == 404
        assert other.get(f"/v1/jobs/{done['id']}/description").status_code == 404


def test_package_data_ships_the_page(tmp_path):
    """What setuptools copies into a build (as for a wheel): the page, its style and, when
    built, the bundle with three.js' license."""
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "from setuptools import setup; setup()",
            "-q",
            "build_py",
            "--build-lib",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    static = tmp_path / "service" / "static"
    assert (static / "index.html").is_file() and (static / "style.css").is_file()
    if BUILD_FILE.is_file():
        assert (static / "build" / "app.js").read_bytes() == BUILD_FILE.read_bytes()
        assert (static / "build" / "three.LICENSE.txt").is_file()
    assert not (tmp_path / "service" / "web").exists(), "the page's sources stay out"


@pytest.mark.parametrize("name", ["package.json", "package-lock.json"])
def test_front_end_dependencies_are_locked(name):
    doc = json.loads((WEB_DIR / name).read_text())
    if name == "package.json":
        assert set(doc["dependencies"]) == {"three"} and "esbuild" in doc["devDependencies"]
        assert all(re.fullmatch(r"\d+\.\d+\.\d+", v) for v in doc["dependencies"].values())
    else:
        assert doc["packages"]["node_modules/three"]["version"] == "0.187.0"
