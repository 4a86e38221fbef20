"""Fixtures of the reliability suite: the API served over real HTTP by uvicorn on a free port
(in a thread of the test process, so each test picks its own limits), two tenants' API keys,
and the session's real Redis (``tests/conftest.py``)."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from worker.embedded import free_port


@dataclass
class Api:
    url: str
    keys: dict[str, str]
    settings: object
    app: object
    log: list[str] = field(default_factory=list)

    def client(self, tenant: str | None = "acme", **kw) -> httpx.Client:
        headers = {"Authorization": f"Bearer {self.keys[tenant]}"} if tenant else {}
        kw.setdefault("timeout", 60)
        return httpx.Client(base_url=self.url, headers=headers, **kw)

    def async_client(self, tenant: str | None = "acme", **kw) -> httpx.AsyncClient:
        headers = {"Authorization": f"Bearer {self.keys[tenant]}"} if tenant else {}
        kw.setdefault("timeout", 60)
        return httpx.AsyncClient(base_url=self.url, headers=headers, **kw)

    @property
    def queue(self):
        return self.app.state.queue


class _Capture(logging.Handler):
    def __init__(self, sink: list[str]) -> None:
        super().__init__(logging.DEBUG)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        self.sink.append(self.format(record))


def serve_app(app, port: int) -> tuple[threading.Thread, object]:
    """uvicorn serving ``app`` on 127.0.0.1:``port`` in a daemon thread; ready on return."""
    import uvicorn

    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    )
    thread = threading.Thread(target=server.run, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise AssertionError("uvicorn did not start")
        time.sleep(0.02)
    return thread, server


@pytest.fixture
def make_api(settings):
    """``make_api(**settings_changes) -> Api``: the app with these settings, keys for the
    tenants ``acme`` and ``globex``, no workers (jobs stay queued), logs captured (DEBUG)."""
    from service.app import create_app
    from service.auth import create_key

    running: list[tuple[threading.Thread, object]] = []
    handlers: list[logging.Handler] = []
    root = logging.getLogger()
    level = root.level

    def make(**changes) -> Api:
        s = settings.model_copy(update=changes)
        keys_path = Path(s.keys_path)
        keys = {t: create_key(keys_path, t)[1] for t in ("acme", "globex")}
        app = create_app(s, reaper=False)
        api = Api("", keys, s, app)
        handler = _Capture(api.log)
        handler.setFormatter(logging.Formatter("%(name)s %(levelname)s %(message)s"))
        root.addHandler(handler)
        root.setLevel(logging.DEBUG)
        handlers.append(handler)
        port = free_port()
        running.append(serve_app(app, port))
        api.url = f"http://127.0.0.1:{port}"
        return api

    yield make
    for thread, server in running:
        server.should_exit = True
        thread.join(10)
    for h in handlers:
        root.removeHandler(h)
    root.setLevel(level)
