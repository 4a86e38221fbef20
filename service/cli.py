"""The ``meshgen`` console script.

It mounts the core's commands (``mesh``, ``validate``, ``schema`` from :mod:`meshing.cli`), so
meshing from the command line needs no server package. ``python -m service.cli`` runs it too.
"""

from __future__ import annotations

from meshing.cli import cli


def main(argv: list[str] | None = None) -> None:
    """Run the ``meshgen`` command line (``argv`` defaults to ``sys.argv[1:]``)."""
    cli.main(args=argv, prog_name="meshgen")


if __name__ == "__main__":
    main()
