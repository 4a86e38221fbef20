"""The core's command line: ``mesh``, ``validate`` and ``schema``.

The ``meshgen`` console script (``service/cli.py``) mounts this group. Every user error ends in
one line ``meshgen: error: <message>`` on stderr and exit code 2 (an invalid or unreadable job,
a limit) or 1 (the mesher failed, an output could not be written); ``meshgen --debug ...``
shows the traceback instead. The meshing modules are imported inside the commands, so
``meshgen schema`` and ``--help`` stay fast.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import click

from meshing.errors import MeshgenError, SpecError
from meshing.spec import OUTPUT_FORMATS, MeshJob, iter_nodes, node_children

EXIT_FAILED = 1
"""The mesher failed on a valid job, or an output could not be written."""
EXIT_INVALID = 2
"""The job is invalid or unreadable, or exceeds a limit (click's usage errors use 2 as well)."""


class InputError(MeshgenError):
    """A command-line input that cannot be used: an unreadable file, an unknown extension."""

    code = "invalid_input"


def _failure(exc: Exception) -> tuple[int, str]:
    """Exit code and one-line message for an exception that ends a command."""
    if isinstance(exc, SpecError | InputError):
        return EXIT_INVALID, str(exc)
    if isinstance(exc, MeshgenError):
        return EXIT_FAILED, str(exc)
    if isinstance(exc, OSError):
        where = f": {exc.filename}" if exc.filename else ""
        return EXIT_FAILED, f"{exc.strerror or exc}{where}"
    name = type(exc).__name__
    return EXIT_FAILED, f"internal error: {name}: {exc} (rerun with --debug for the traceback)"


class _Group(click.Group):
    """A group that turns errors into one line on stderr (or a traceback with --debug)."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except (click.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise
        except Exception as exc:
            if ctx.params.get("debug"):
                raise
            code, message = _failure(exc)
            click.echo(f"meshgen: error: {' '.join(message.split())}", err=True)
            ctx.exit(code)


class _LogFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"meshgen: {record.levelname.lower()}: {record.getMessage()}"


def _configure_logging(debug: bool) -> None:
    """Show the core's warnings (everything with --debug) on stderr, once per process."""
    logger = logging.getLogger("meshing")
    logger.handlers = [h for h in logger.handlers if not getattr(h, "_meshgen_cli", False)]
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_LogFormatter())
    handler._meshgen_cli = True  # type: ignore[attr-defined]
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG if debug else logging.WARNING)
    logger.propagate = False


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show tracebacks and debug logging.")
@click.version_option(package_name="meshgen", prog_name="meshgen")
def cli(debug: bool) -> None:
    """meshgen: tetrahedral Delaunay meshes of implicit domains.

    A job is a JSON document (shared/SPEC-FORMAT.md); `meshgen schema` prints its JSON Schema.
    """
    _configure_logging(debug)


# --- helpers -------------------------------------------------------------------------------------


DATA_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".xyz")
"""Files that ``meshgen mesh`` reads as data (a JSON file is a job, or contours if it has
``sections`` and no ``domain``)."""


def _read_job(path: Path, *, data_ok: bool = False) -> MeshJob | None:
    """The job in ``path``; with ``data_ok``, None when the file holds data instead (a geometry
    file by its extension, or JSON with contour ``sections`` and no ``domain``)."""
    from meshing.spec import _load_json, parse_job

    suffix = path.suffix.lower()
    if data_ok and suffix in DATA_SUFFIXES:
        return None
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from exc
    if not (data_ok and suffix == ".json"):
        return parse_job(data)
    doc = _load_json(data)  # parsed once, whichever it holds
    if isinstance(doc, list) or (
        isinstance(doc, dict) and "sections" in doc and "domain" not in doc
    ):
        return None
    return parse_job(doc)


def _data_job(path: Path, h: float | None, epsilon: float | None) -> MeshJob:
    """The job that meshes one data file with the global size ``h``."""
    from meshing.spec import parse_job

    if h is None:
        raise InputError(f"{path}: give the target edge length with -h/--size to mesh a data file")
    node: dict[str, Any] = {"type": "file", "path": str(path.resolve()), "name": path.stem}
    if epsilon is not None:
        node["epsilon"] = epsilon
    return parse_job({"version": 1, "domain": node, "sizing": {"h": h}})


def _format_of(path: Path) -> str:
    fmt = path.suffix.lower().removeprefix(".")
    if fmt not in OUTPUT_FORMATS:
        known = ", ".join("." + f for f in OUTPUT_FORMATS)
        raise InputError(f"cannot tell the format of {path}: its extension must be one of {known}")
    return fmt


def _num(x: Any, spec: str = ".3g") -> str:
    return "n/a" if x is None else format(x, spec)


def _vec(v: Any) -> str:
    return "[" + ", ".join(_num(c) for c in v) + "]"


class _Reporter:
    """Shows pipeline ``Progress`` events: a tqdm bar on a terminal, else one line per stage."""

    def __init__(self, mode: str) -> None:
        self.mode = mode  # "bar", "lines" or "off"
        self.bar: Any = None
        self.stage: str | None = None
        self.last: Any = None
        self.since = time.perf_counter()

    def __call__(self, p: Any) -> None:
        if self.mode == "off":
            return
        if p.stage != self.stage:
            self._stage_done()
            self.stage, self.since = p.stage, time.perf_counter()
        self.last = p
        if self.mode == "bar":
            self._draw(p)

    def _describe(self, p: Any) -> str:
        parts = []
        if p.total:
            parts.append(f"it {p.iteration}/{p.total}")
        elif p.iteration:
            parts.append(f"it {p.iteration}")
        if p.min_dihedral is not None:
            parts.append(f"min dihedral {p.min_dihedral:.1f} deg")
        if p.message:
            parts.append(p.message)
        return ", ".join(parts)

    def _draw(self, p: Any) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=100,
                file=sys.stderr,
                bar_format="{desc:>8}: {percentage:3.0f}%|{bar:24}| {elapsed}<{remaining}{postfix}",
                dynamic_ncols=True,
            )
        self.bar.set_description_str(p.stage, refresh=False)
        self.bar.set_postfix_str(self._describe(p), refresh=False)
        self.bar.n = round(100 * min(max(p.fraction, 0.0), 1.0), 1)
        self.bar.refresh()

    def _stage_done(self) -> None:
        if self.mode == "lines" and self.last is not None:
            took = time.perf_counter() - self.since
            detail = self._describe(self.last)
            click.echo(
                f"meshgen: {self.stage}: {detail + ', ' if detail else ''}{took:.1f} s", err=True
            )

    def close(self, finished: bool = True) -> None:
        """End the display; an unfinished stage (the job failed) gets no line of its own."""
        if finished:
            self._stage_done()
        self.last = None
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# --- commands ------------------------------------------------------------------------------------


@cli.command()
def schema() -> None:
    """Print the JSON Schema of a job description."""
    from meshing.spec import job_schema

    click.echo(json.dumps(job_schema(), indent=2))


@cli.command()
@click.argument("spec", type=click.Path(path_type=Path))
@click.option("--max-vertices", type=click.IntRange(min=1), help="Vertex cap of the estimate.")
def validate(spec: Path, max_vertices: int | None) -> None:
    """Check the job SPEC and estimate its size, without meshing.

    Exits with 2 if the job is invalid or its vertex estimate exceeds the cap.
    """
    job = _read_job(spec)
    from meshing.estimate import preflight

    kwargs = {} if max_vertices is None else {"max_vertices": max_vertices}
    est = preflight(job, **kwargs)

    nodes = list(iter_nodes(job.domain))
    leaves = sum(1 for n in nodes if not node_children(n))
    regions = sum(len(list(iter_nodes(f.region))) for f in job.sizing.fields)
    bounds = getattr(est, "bounds", None)
    if bounds is not None:
        where = "given" if job.options.bounds is not None else "from the domain"
        bounds_text = f"{_vec(bounds[0])} .. {_vec(bounds[1])} ({where})"
    else:
        bounds_text = "derived from the domain"
    click.echo(f"{spec}: valid job (version {job.version})")
    click.echo(f"  domain:   {len(nodes)} nodes, {leaves} leaves; sizing regions: {regions} nodes")
    click.echo(f"  bounds:   {bounds_text}")
    click.echo(f"  sizing:   h = {_num(job.sizing.h)}, {len(job.sizing.fields)} field(s)")
    click.echo(f"  estimate: volume {_num(est.volume)}, area {_num(est.area)}")
    click.echo(
        f"  vertices: about {_num(est.vertices, ',.0f')} (cap {_num(est.max_vertices, ',')})"
    )


@cli.command(context_settings={"help_option_names": ["--help"]})
@click.argument("spec", type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--output",
    type=click.Path(path_type=Path, dir_okay=False),
    help="Mesh file; its extension names the format (" + ", ".join(OUTPUT_FORMATS) + "). "
    "Required for a job; for a data file the default is <name>.vtu here.",
)
@click.option(
    "-h",
    "--size",
    "size",
    type=click.FloatRange(min=0, min_open=True),
    help="Target edge length: required to mesh a data file, overrides sizing.h of a job.",
)
@click.option(
    "--epsilon",
    type=click.FloatRange(min=0, min_open=True),
    help="Smoothing length of a data file's reconstruction (default: the node's default).",
)
@click.option(
    "--report",
    type=click.Path(path_type=Path, dir_okay=False),
    help="Write the quality report (JSON) here.",
)
@click.option(
    "--format",
    "formats",
    type=click.Choice(OUTPUT_FORMATS),
    multiple=True,
    help="Also write this format next to the output (same stem); repeatable. "
    "Default: the job's `outputs`.",
)
@click.option("--seed", type=int, help="Override options.seed.")
@click.option("--max-iterations", type=int, help="Override options.max_iterations.")
@click.option("--no-optimize", is_flag=True, help="Skip the variational optimization.")
@click.option("--max-vertices", type=click.IntRange(min=1), help="Vertex cap of the estimate.")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
def mesh(
    spec: Path,
    output: Path | None,
    size: float | None,
    epsilon: float | None,
    report: Path | None,
    formats: tuple[str, ...],
    seed: int | None,
    max_iterations: int | None,
    no_optimize: bool,
    max_vertices: int | None,
    quiet: bool,
) -> None:
    """Mesh SPEC, a job description or a data file, and write the mesh to OUTPUT.

    SPEC is a job (JSON) or a geometry file meshed on its own: a triangle soup (STL, OBJ, PLY,
    OFF), an oriented point cloud (XYZ with normals, PLY without faces) or contours (JSON with
    "sections"), e.g. `meshgen mesh model.stl -h 0.05`. Besides OUTPUT, every format given with
    --format (or, without it, every format in the job's `outputs`) is written next to it under
    the same stem.
    """
    started = time.perf_counter()
    job = _read_job(spec, data_ok=True)
    if job is None:
        job = _data_job(spec, size, epsilon)
        size = None
        if output is None:
            output = Path(spec.stem + ".vtu")
    else:
        if epsilon is not None:
            raise InputError("--epsilon applies to data files; set `epsilon` in the job")
        if output is None:
            raise InputError("give the mesh file with -o/--output")
    overrides = {"seed": seed, "max_iterations": max_iterations}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if no_optimize:
        overrides["optimize"] = False
    if overrides or size is not None:
        from meshing.spec import parse_job

        data = job.model_dump(mode="json")
        data["options"].update(overrides)
        if size is not None:
            data["sizing"]["h"] = size
        try:
            job = parse_job(data)
        except SpecError as exc:  # the job was valid: the override is at fault
            path, message = exc.errors[0]
            raise InputError(
                f"--{path.removeprefix('options.').replace('_', '-')}: {message}"
            ) from exc

    main_format = _format_of(output)
    extra = formats if formats else tuple(job.outputs)
    targets = {main_format: output}
    for fmt in extra:
        targets.setdefault(fmt, output.with_suffix("." + fmt))
    for path in [*targets.values(), *([report] if report else [])]:
        if not path.parent.is_dir():
            raise InputError(f"cannot write {path}: directory {path.parent} does not exist")

    from meshing.io import write_mesh
    from meshing.pipeline import generate

    mode = "off" if quiet else ("bar" if sys.stderr.isatty() else "lines")
    reporter = _Reporter(mode)
    kwargs = {} if max_vertices is None else {"max_vertices": max_vertices}
    try:
        if mode == "bar":
            from tqdm.contrib.logging import logging_redirect_tqdm

            with logging_redirect_tqdm(loggers=[logging.getLogger("meshing")]):
                result = generate(job, progress=reporter, **kwargs)
        else:
            result = generate(job, progress=reporter, **kwargs)
    except BaseException:
        reporter.close(finished=False)
        raise
    reporter.close()

    written: list[Path] = []
    for fmt, path in targets.items():
        written += write_mesh(path, result, fmt) or [path]
    if report is not None:
        report.write_text(json.dumps(result.report, indent=2) + "\n")

    rep = result.report
    click.echo(
        f"{len(result.points):,} vertices, {len(result.tets):,} tets, "
        f"dihedral min {_num(rep.get('dihedral_min_deg'), '.1f')} "
        f"max {_num(rep.get('dihedral_max_deg'), '.1f')} deg, "
        f"{time.perf_counter() - started:.1f} s: {', '.join(map(str, written))}"
    )
