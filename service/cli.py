"""The ``meshgen`` console script.

It mounts the core's commands (``mesh``, ``validate``, ``schema`` from :mod:`meshing.cli`), so
meshing from the command line needs no server package, and adds the service's: ``serve`` (API +
workers, with an embedded Redis when ``MESHGEN_REDIS_URL`` is unset), ``worker`` (workers for a
Redis elsewhere), ``submit`` (a client of a running service) and ``keys`` (API keys).
``python -m service.cli`` runs it too.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import signal
import sys
import threading
from pathlib import Path

import click

from meshing.cli import cli

LOOPBACK_NAMES = {"localhost", "localhost.localdomain"}


def _is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _log_setup() -> None:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(process)d %(name)s %(levelname)s %(message)s"
    )


@cli.command()
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option("--port", default=8000, show_default=True, type=int)
@click.option(
    "--workers", type=click.IntRange(0), default=None, help="Worker processes [MESHGEN_WORKERS]."
)
def serve(host: str, port: int, workers: int | None) -> None:
    """Run the API and N worker processes (Ctrl-C stops them all).

    With MESHGEN_REDIS_URL unset, an embedded Redis is started with its files in the data
    directory (append-only on). Without API keys the service only listens on loopback and
    serves one local tenant. The web page is at /; in a source checkout its scripts are built
    first when npm is installed.
    """
    from service.auth import Keyring
    from worker.embedded import EmbeddedRedis, free_port
    from worker.runner import run_workers
    from worker.settings import Settings

    settings = Settings()
    n = settings.workers if workers is None else workers
    keyring = Keyring(settings.keys_path)
    if keyring.open_mode and not _is_loopback(host):
        raise click.UsageError(
            f"refusing to listen on {host} without API keys; create one with "
            "`meshgen keys create --tenant NAME` or listen on 127.0.0.1"
        )
    _log_setup()
    embedded = None
    if not settings.redis_url:
        embedded = EmbeddedRedis(settings.data_dir / "redis", port=free_port())
        settings = settings.model_copy(update={"redis_url": embedded.url})
    stop = threading.Event()
    supervisor = threading.Thread(
        target=run_workers,
        args=(settings, n),
        kwargs={"stop": stop, "reaper": False},
        name="workers",
        daemon=True,
    )
    try:
        # the workers first: their warm-up (2-5 s) overlaps the start of Redis and of the API,
        # and they wait for Redis after it (R8: resumption within 10 s of a restart)
        supervisor.start()
        if embedded is not None:
            embedded.start()
        import uvicorn

        from service.app import create_app
        from service.webbuild import ensure_built

        ensure_built()  # a source checkout with npm serves a current web page
        where = f"embedded Redis {embedded.url}" if embedded else "Redis at MESHGEN_REDIS_URL"
        tenant = "one local tenant, no API key" if keyring.open_mode else "API keys required"
        click.echo(
            f"meshgen: serving http://{host}:{port} ({n} workers, {where}, "
            f"data in {settings.data_dir}, {tenant})",
            err=True,
        )
        app = create_app(settings)
        # uvicorn shuts down gracefully on SIGINT/SIGTERM, then re-raises the signal: make that
        # an exception, so the workers and the embedded Redis are stopped below
        signal.signal(signal.SIGTERM, _interrupt)
        uvicorn.Server(
            uvicorn.Config(app, host=host, port=port, log_level="info", access_log=False)
        ).run()
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        if supervisor.is_alive():
            supervisor.join(30)
        if embedded is not None:
            embedded.stop()
        click.echo("meshgen: stopped", err=True)


@cli.command()
@click.option("--workers", type=click.IntRange(1), default=1, show_default=True)
def worker(workers: int) -> None:
    """Run worker processes against MESHGEN_REDIS_URL (and the reaper)."""
    from worker.runner import run_workers
    from worker.settings import Settings

    settings = Settings()
    if not settings.redis_url:
        raise click.UsageError("MESHGEN_REDIS_URL is not set")
    _log_setup()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    run_workers(settings, workers, stop=stop)


@cli.command()
@click.argument("spec", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--server", default="http://127.0.0.1:8000", show_default=True)
@click.option("--key", envvar="MESHGEN_API_KEY", default=None, help="API key [MESHGEN_API_KEY].")
@click.option("--wait", "wait_", is_flag=True, help="Wait for the job to end (progress bar).")
@click.option(
    "-o", "--output", type=click.Path(dir_okay=False, path_type=Path), help="Download the mesh."
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
def submit(
    spec: Path, server: str, key: str | None, wait_: bool, output: Path | None, quiet: bool
) -> None:
    """Submit SPEC.json to a running service; with --wait, wait and optionally download."""
    from service.client import FORMAT_OF_SUFFIX, ApiError, Client

    try:
        doc = json.loads(spec.read_bytes())
    except (OSError, ValueError) as exc:
        raise click.UsageError(f"cannot read {spec}: {exc}") from exc
    if output is not None:
        fmt = FORMAT_OF_SUFFIX.get(output.suffix.lower())
        if fmt is None:
            raise click.UsageError(f"cannot tell the mesh format of {output}")
        outputs = doc.get("outputs") if isinstance(doc, dict) else None
        if isinstance(doc, dict) and fmt not in (outputs or ["vtu"]):
            doc["outputs"] = [*(outputs or ["vtu"]), fmt]
        wait_ = True
    with Client(server, key) as client:
        try:
            job = client.submit(doc)
            click.echo(f"meshgen: job {job['id']} {job['state']}", err=True)
            if not wait_:
                click.echo(job["id"])
                return
            job = client.wait(job["id"], progress=not quiet and sys.stderr.isatty())
            if job["state"] != "succeeded":
                err = job.get("error") or {}
                click.echo(
                    f"meshgen: error: job {job['state']}: {err.get('message', '')}", err=True
                )
                sys.exit(1)
            if output is not None:
                client.download(job["id"], output)
                click.echo(f"{job['id']}: {output}")
            else:
                click.echo(job["id"])
        except ApiError as exc:
            problem = exc.problem
            where = "; ".join(f"{e['path']}: {e['message']}" for e in problem.get("errors", [])[:3])
            click.echo(f"meshgen: error: {exc}" + (f" ({where})" if where else ""), err=True)
            sys.exit(2 if 400 <= exc.status < 500 else 1)


@cli.group()
def keys() -> None:
    """API keys (stored hashed in MESHGEN_API_KEYS_FILE, default <data dir>/api_keys.json)."""


@keys.command("create")
@click.option("--tenant", required=True)
def keys_create(tenant: str) -> None:
    """Create a key for TENANT and print it (shown only this once)."""
    from service.auth import create_key
    from worker.settings import Settings

    try:
        key_id, key = create_key(Settings().keys_path, tenant)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    click.echo(f"meshgen: key {key_id} for tenant {tenant}", err=True)
    click.echo(key)


@keys.command("list")
def keys_list() -> None:
    """List the keys (ids, tenants, revoked), never the keys themselves."""
    from service.auth import list_keys
    from worker.settings import Settings

    for k in list_keys(Settings().keys_path):
        click.echo(f"{k['id']}\t{k['tenant']}\t{'revoked' if k.get('revoked') else 'active'}")


@keys.command("revoke")
@click.argument("key_id")
def keys_revoke(key_id: str) -> None:
    """Revoke the key KEY_ID."""
    from service.auth import revoke_key
    from worker.settings import Settings

    if not revoke_key(Settings().keys_path, key_id):
        raise click.UsageError(f"no key {key_id}")


def main(argv: list[str] | None = None) -> None:
    """Run the ``meshgen`` command line (``argv`` defaults to ``sys.argv[1:]``)."""
    cli.main(args=argv, prog_name="meshgen")


if __name__ == "__main__":
    main()
