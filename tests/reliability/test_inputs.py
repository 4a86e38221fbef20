"""S2-S7: bad input over real HTTP gets a clear 4xx with a stable error code, never a 5xx,
never an echo of the input, within the times of RELIABILITY.md."""

from __future__ import annotations

import asyncio
import copy
import ctypes
import json
import math
import re
import time

import pytest

from tests.conftest import SAMPLE

PROBLEM = "application/problem+json"
CODES = {
    400: {"invalid_json", "invalid_spec", "too_deep"},
    413: {"too_large"},
    415: {"unsupported_media_type"},
    422: {
        "invalid_spec",
        "too_deep",
        "too_many_nodes",
        "limit_exceeded",
        "empty_domain",
        "unestimable",
    },
}
"""The stable error codes a bad job description may get, by status."""
MARK = "ZQXECHOZQX" * 100
"""Put into bad inputs; a problem may quote a short excerpt of a bad value (the spec's messages
cut strings at 40 characters), never the value."""
EXCERPT = MARK[:40]

RICH = {
    "version": 1,
    "domain": {
        "type": "difference",
        "children": [
            {"type": "box", "center": [0, 0, 0], "size": [2, 2, 2], "name": "block"},
            {
                "type": "rotate",
                "axis": [0, 0, 1],
                "angle": 30,
                "child": {
                    "type": "cylinder",
                    "center": [0, 0, 0],
                    "axis": [0, 0, 1],
                    "radius": 0.4,
                    "height": 3,
                },
            },
        ],
    },
    "sizing": {
        "h": 0.5,
        "fields": [{"region": {"type": "sphere", "center": [1, 1, 1], "radius": 0.5}, "h": 0.3}],
    },
    "options": {"seed": 3, "max_iterations": 5, "optimize": False, "boundary": "slip"},
    "outputs": ["vtu"],
}
"""A valid job with a number, integer, boolean, string and list at many paths."""


OPTIONAL = {"name", "max_iterations"}


@pytest.fixture
def api(make_api):
    return make_api(rate_limit_per_min=0, max_active_jobs=0, max_stored_mb=0)


def leaves(doc, path=()):
    """``(path, value)`` of every scalar in ``doc``."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from leaves(v, (*path, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from leaves(v, (*path, i))
    else:
        yield path, doc


def objects(doc, path=()):
    if isinstance(doc, dict):
        yield path
        for k, v in doc.items():
            yield from objects(v, (*path, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from objects(v, (*path, i))


def put(doc, path, value):
    out = copy.deepcopy(doc)
    node = out
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return out


def json_path(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def post_all(api, bodies: list[bytes], content_type="application/json"):
    """POST every body to /v1/jobs (20 at a time); returns the responses and the seconds."""

    async def go():
        sem = asyncio.Semaphore(20)
        async with api.async_client() as c:

            async def one(body):
                async with sem:
                    t0 = time.perf_counter()
                    r = await c.post(
                        "/v1/jobs", content=body, headers={"Content-Type": content_type}
                    )
                    return r, time.perf_counter() - t0

            return await asyncio.gather(*(one(b) for b in bodies))

    return asyncio.run(go())


def check_refusals(api, replies, statuses=(400, 422)):
    """Every reply a problem document of an allowed status with a stable code, small and
    without the marker; returns the status histogram."""
    hist: dict[int, int] = {}
    for r, _ in replies:
        hist[r.status_code] = hist.get(r.status_code, 0) + 1
        assert r.status_code in statuses, r.text[:500]
        assert r.headers["content-type"] == PROBLEM
        body = r.json()
        assert body["code"] in CODES[r.status_code], body
        assert len(r.content) <= 4096
        assert EXCERPT not in r.text
    return hist


def stored_jobs(api) -> int:
    with api.client() as c:
        return len(c.get("/v1/jobs?page_size=100").json()["jobs"])


def test_s2_malformed_wrong_types_bools_extra_fields(api):
    """S2 (and S4's part of it): a hand corpus of about 300 bad bodies: 100 % 4xx."""
    text = json.dumps(RICH)
    bodies: list[bytes] = []
    # malformed JSON: every 25th prefix, broken tokens, trailing garbage, not UTF-8
    bodies += [text[:i].encode() for i in range(1, len(text) - 1, 25)]
    bodies += [
        b"",
        b"   ",
        b"{",
        b"}",
        b"[1,",
        b"{'version': 1}",
        b'{"version": 1,}',
        b'{"version": 01}',
        b'{"version": 1} trailing',
        b'{"version": 1}{"version": 1}',
        b"\xff\xfe\x00{",
        b'{"version": "\xc3\x28"}',
        b"null",
        b"[]",
        b"1",
        json.dumps(MARK).encode(),
        b"true",
        text.replace(":", "=").encode(),
        text.replace('"', "'").encode(),
    ]
    n_malformed = len(bodies)
    # wrong types at every scalar, booleans where numbers go, strings where numbers go
    for path, value in leaves(RICH):
        # null means "not given" for the optional fields
        candidates = [[], {"x": MARK}] + ([] if path[-1] in OPTIONAL else [None])
        if isinstance(value, bool):
            candidates += [1, "true"]
        elif isinstance(value, int | float):
            candidates += [True, False, str(value), MARK]
        elif isinstance(value, str):
            candidates += [1, True, MARK]
        for bad in candidates:
            bodies.append(json.dumps(put(RICH, path, bad)).encode())
    # unknown fields in every object
    for path in objects(RICH):
        doc = copy.deepcopy(RICH)
        node = doc
        for p in path:
            node = node[p]
        node[MARK] = MARK
        bodies.append(json.dumps(doc).encode())
    # wrong list lengths, wrong discriminator, wrong version
    bodies += [
        json.dumps(put(RICH, ("domain", "children", 0, "center"), [0, 0])).encode(),
        json.dumps(put(RICH, ("domain", "children", 0, "center"), [0, 0, 0, 0])).encode(),
        json.dumps(put(RICH, ("domain", "type"), MARK)).encode(),
        json.dumps(put(RICH, ("version",), 2)).encode(),
        json.dumps(put(RICH, ("outputs",), ["exe"])).encode(),
        json.dumps(put(RICH, ("domain", "children"), [])).encode(),
    ]
    before = stored_jobs(api)
    replies = post_all(api, bodies)
    hist = check_refusals(api, replies)
    for (r, _), body in zip(replies[:n_malformed], bodies[:n_malformed], strict=True):
        assert r.status_code in (400, 422), body
    for r, _ in replies[n_malformed:]:
        assert r.status_code == 422 and r.json()["errors"][0]["path"], r.text
    assert stored_jobs(api) == before
    print(
        f"S2: {len(bodies)} bad bodies: {hist}, 0 accepted, 0 5xx, largest reply "
        f"{max(len(r.content) for r, _ in replies)} B"
    )


NON_FINITE = ["NaN", "Infinity", "-Infinity", "1e309", "-1e309"]
EXTREME = ["1e308", "-1e308", "-0.0", "5e-324", "-5e-324", "1e-310", "2.2250738585072014e-308"]


def test_s3_non_finite_and_extreme_numbers(api, redis_client):
    """S3: NaN, +-Infinity (and literals that overflow to it) at every number of the job get
    422; huge, negative-zero and denormal values get a 4xx or are accepted as finite values;
    0 5xx, 0 non-finite values in any stored job."""
    text = json.dumps(RICH)
    numbers = [
        (p, v) for p, v in leaves(RICH) if isinstance(v, int | float) and not isinstance(v, bool)
    ]
    bodies, kinds = [], []
    for path, _ in numbers:
        for literal in NON_FINITE + EXTREME:
            doc = put(RICH, path, "__NUM__")
            bodies.append(json.dumps(doc).replace('"__NUM__"', literal).encode())
            kinds.append((json_path(path), literal))
    assert len(bodies) >= 200
    replies = post_all(api, bodies)
    accepted = 0
    for (r, _), (path, literal) in zip(replies, kinds, strict=True):
        assert r.status_code < 500, (path, literal, r.text)
        if literal in NON_FINITE:
            assert r.status_code == 422, (path, literal, r.text)
            assert r.json()["code"] == "invalid_spec"
            assert r.json()["errors"][0]["path"] == path, (path, r.json())
        elif r.status_code == 202:
            accepted += 1
        else:
            assert r.status_code == 422 and r.json()["code"] in CODES[422], r.text
    prefix = api.settings.key_prefix
    for key in redis_client.scan_iter(f"{prefix}:job:*"):
        spec = json.loads(redis_client.hget(key, "spec"))
        assert all(math.isfinite(v) for _, v in leaves(spec) if isinstance(v, float)), spec
    assert text  # the corpus was built from a valid job
    print(
        f"S3: {len(bodies)} bodies, {len(numbers)} number positions: non-finite 100 % 422, "
        f"extreme values {accepted} accepted as finite, the rest 422; 0 5xx"
    )


@pytest.mark.parametrize(
    ("path", "value"),
    [
        (("domain", "children", 0, "size"), [0, 1, 1]),
        (("domain", "children", 0, "size"), [-1, 1, 1]),
        (("domain", "children", 1, "child", "radius"), 0),
        (("domain", "children", 1, "child", "radius"), -0.4),
        (("domain", "children", 1, "child", "height"), 0),
        (("domain", "children", 1, "child", "axis"), [0, 0, 0]),
        (("sizing", "h"), 0),
        (("sizing", "h"), -0.5),
        (("sizing", "fields", 0, "h"), 0),
        (("sizing", "fields", 0, "region", "radius"), 0),
        (("options", "bounds"), {"min": [1, 1, 1], "max": [0, 0, 0]}),
        (("options", "bounds"), {"min": [0, 0, 0], "max": [0, 1, 1]}),
        (("options", "max_iterations"), 0),
        (("options", "max_iterations"), -1),
    ],
)
def test_s4_zero_and_negative_sizes(api, path, value):
    """S4: zero or negative sizes, empty bounds, h <= 0: 422 naming the path."""
    with api.client() as c:
        r = c.post("/v1/jobs", json=put(RICH, path, value))
    assert r.status_code == 422, r.text
    assert r.json()["code"] == "invalid_spec"
    assert r.json()["errors"][0]["path"].startswith(json_path(path)), r.json()


def test_s4_more_primitives(api):
    bad = [
        {"type": "sphere", "center": [0, 0, 0], "radius": 0},
        {"type": "ellipsoid", "center": [0, 0, 0], "radii": [1, 0, 1]},
        {"type": "torus", "center": [0, 0, 0], "axis": [0, 0, 1], "major": 0.5, "minor": 0.5},
        {"type": "torus", "center": [0, 0, 0], "axis": [0, 0, 1], "major": 0.5, "minor": 0.7},
        {"type": "cone", "base": [0, 0, 0], "axis": [0, 0, 1], "radius": 1, "height": 0},
        {"type": "scale", "factor": 0, "child": SAMPLE["domain"]},
        {"type": "scale", "factor": -2, "child": SAMPLE["domain"]},
    ]
    with api.client() as c:
        for node in bad:
            r = c.post("/v1/jobs", json={**SAMPLE, "domain": node})
            assert r.status_code == 422 and r.json()["code"] == "invalid_spec", (node, r.text)
            assert r.json()["errors"][0]["path"].startswith("domain"), r.json()
    print(
        "S4: 14 zero/negative sizes, empty bounds, h <= 0 in a CSG job and 7 bad primitives: "
        "100 % 422 invalid_spec naming the path"
    )


def test_s5_too_fine_h_is_refused_fast_and_not_enqueued(api):
    """S5: an h whose estimate is ten times the vertex cap: 422 limit_exceeded within 50 ms
    (best of five; every one within 1 s), nothing enqueued."""
    with api.client() as c:
        # the vertex count grows as h^-3 once h is small against the ball's radius (the
        # estimate's surface refinement term is 0 from h = R / 5 on): scale h from 0.1 so the
        # estimate is 10x the cap
        est = c.post("/v1/jobs:validate", json=put(SAMPLE, ("sizing", "h"), 0.1)).json()
        h = 0.1 * (est["estimate"]["vertices"] / (10 * api.settings.max_vertices)) ** (1 / 3)
        times = []
        for i in range(5):
            doc = put(SAMPLE, ("sizing", "h"), h * (1 + i * 1e-6))  # not the cached estimate
            t0 = time.perf_counter()
            r = c.post("/v1/jobs", json=doc)
            times.append(time.perf_counter() - t0)
            assert r.status_code == 422 and r.json()["code"] == "limit_exceeded", r.text
            assert r.json()["errors"][0]["path"] == "sizing.h"
            about = re.search(r"about ([\d,]+) vertices", r.json()["errors"][0]["message"])
            ratio = int(about.group(1).replace(",", "")) / api.settings.max_vertices
            assert 9 < ratio < 11, r.text
        assert api.queue.queue_length() == 0 and stored_jobs(api) == 0
    assert min(times) < 0.05 and max(times) < 1.0, times
    print(
        f"S5: h = {h:.4g} (estimate 10x the cap {api.settings.max_vertices}): 422 "
        f"limit_exceeded in {min(times) * 1000:.1f} ms (best of 5, worst "
        f"{max(times) * 1000:.0f} ms), nothing enqueued"
    )


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def _trim() -> None:
    """Hand the C heap's free pages back to the OS (glibc ``malloc_trim``), so that RSS counts
    what the process holds, not what malloc keeps cached for reuse: after a freed multi-MB
    body glibc raises its mmap threshold and serves the next large buffers from a heap it does
    not shrink by itself."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: RSS as it is
        pass


def test_s6_depth_and_width(api):
    """S6: CSG depth 33 gives 422 too_deep; JSON nesting 10^3 and 10^5 gives 400 within
    50 ms (best of three); 10^5 children gives 422 too_many_nodes; the API's memory grows by
    at most 50 MiB."""
    import gc

    def nested(depth: int) -> dict:
        node = SAMPLE["domain"]
        for _ in range(depth - 1):
            node = {"type": "translate", "offset": [0, 0, 0], "child": node}
        return node

    with api.client() as c:  # the first job loads the mesher's modules: not the growth asked
        assert c.post("/v1/jobs:validate", json=SAMPLE).status_code == 200
    gc.collect()
    _trim()
    rss0 = _rss_mb()
    with api.client() as c:
        r = c.post("/v1/jobs", json={**SAMPLE, "domain": nested(32)})
        assert r.status_code == 202, r.text
        r = c.post("/v1/jobs", json={**SAMPLE, "domain": nested(33)})
        assert r.status_code == 422 and r.json()["code"] == "too_deep", r.text
        figures = {}
        for depth in (10**3, 10**5):
            body = '{"version": 1, "domain": ' + '{"type": "union", "children": [' * depth
            body += json.dumps(SAMPLE["domain"]) + "]}" * depth + "}"
            best = 1e9
            for _ in range(3):
                t0 = time.perf_counter()
                r = c.post("/v1/jobs", content=body, headers={"Content-Type": "application/json"})
                best = min(best, time.perf_counter() - t0)
                assert r.status_code == 400 and r.json()["code"] == "too_deep", r.text[:300]
            figures[depth] = best
            assert best < 0.05, (depth, best)
        wide = {"type": "union", "children": [SAMPLE["domain"]] * 10**5}
        t0 = time.perf_counter()
        r = c.post("/v1/jobs", json={**SAMPLE, "domain": wide})
        t_wide = time.perf_counter() - t0
        assert r.status_code == 422 and r.json()["code"] == "too_many_nodes", r.text
        assert t_wide < 5.0  # a hang guard: 0.7 s at load 4, 2.1 s at load 6 (no target)
    # the API's growth, not the test's own data: the 10^5-deep body and the last response,
    # which holds its request's 10^5-children body, are this client's (about 11 MB)
    del body, wide, r
    gc.collect()
    _trim()
    growth = _rss_mb() - rss0
    assert growth <= 50, growth
    print(
        f"S6: depth 33 -> 422 too_deep; JSON depth 10^3 -> 400 in {figures[10**3] * 1000:.1f} "
        f"ms, 10^5 -> 400 in {figures[10**5] * 1000:.1f} ms; 10^5 children -> 422 in "
        f"{t_wide * 1000:.0f} ms; process RSS growth {growth:.1f} MiB"
    )


def test_s7_huge_arrays(api):
    """S7: a 10^6-vertex soup (about 13 MiB) over the 8 MiB limit gets 413 within 200 ms, with
    Content-Length and chunked; 130 MiB announced by Content-Length too; a soup over the
    item limit but under the body limit gets 422 within 1 s."""
    vertex = "[0.123456,0.654321,0.5]"
    soup = '{"version":1,"sizing":{"h":0.5},"domain":{"type":"soup","faces":[[0,1,2]],"vertices":['
    big = (soup + ",".join([vertex] * 10**6) + "]}}").encode()
    assert len(big) > api.settings.max_body_bytes
    with api.client() as c:
        t0 = time.perf_counter()
        r = c.post("/v1/jobs", content=big, headers={"Content-Type": "application/json"})
        t_length = time.perf_counter() - t0
        assert r.status_code == 413 and r.json()["code"] == "too_large"

        def chunks(data, size=65536):
            for i in range(0, len(data), size):
                yield data[i : i + size]

        t0 = time.perf_counter()
        r = c.post("/v1/jobs", content=chunks(big), headers={"Content-Type": "application/json"})
        t_chunked = time.perf_counter() - t0
        assert r.status_code == 413 and r.json()["code"] == "too_large"

        huge = 130 * 2**20
        block = b" " * 65536

        def spaces():
            for _ in range(huge // len(block)):
                yield block

        t0 = time.perf_counter()
        r = c.post(
            "/v1/jobs",
            content=spaces(),
            headers={"Content-Type": "application/json", "Content-Length": str(huge)},
        )
        t_huge = time.perf_counter() - t0
        assert r.status_code == 413
    assert t_length < 0.2 and t_chunked < 0.2 and t_huge < 0.2, (t_length, t_chunked, t_huge)
    over = (soup + ",".join(["[0,0,0]"] * 600_000) + "]}}").encode()
    assert len(over) < api.settings.max_body_bytes
    times = []
    with api.client() as c:
        for _ in range(3):
            t0 = time.perf_counter()
            r = c.post("/v1/jobs", content=over, headers={"Content-Type": "application/json"})
            times.append(time.perf_counter() - t0)
            assert r.status_code == 422 and r.json()["code"] == "invalid_spec", r.text[:300]
            message = "must have at most 500000 items (got 600000)"
            assert r.json()["errors"] == [{"path": "domain.vertices", "message": message}]
            assert len(r.content) < 4096
    # the over-long array is found on the raw bytes and never parsed (meshing.spec._long_arrays)
    assert max(times) <= 1.0, times
    print(
        f"S7: 13 MiB soup -> 413 in {t_length * 1000:.0f} ms (Content-Length), "
        f"{t_chunked * 1000:.0f} ms (chunked); 130 MiB announced -> 413 in "
        f"{t_huge * 1000:.0f} ms; 600000 vertices in {len(over) / 2**20:.1f} MiB -> 422 in "
        f"{min(times) * 1000:.0f} ms (best of 3, worst {max(times) * 1000:.0f} ms)"
    )
