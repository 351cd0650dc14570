"""The ``gkdata`` command: thin click wrappers over the gkdata library.

The commands live by topic: ``ingest`` / ``info`` / ``validate`` in :mod:`gkcli.ingest_cli`,
``synth`` / ``demo`` in :mod:`gkcli.synth_cli`, ``render-gt`` / ``show`` in :mod:`gkcli.view_cli`,
``build-ajd`` / ``review`` in :mod:`gkcli.curate_cli`, ``check-grasps`` in :mod:`gkcli.check_cli`; this module is the group that holds them.

Exit codes (all commands): 0 success; 1 the data failed a check (``--strict`` problem, ``validate``
found errors); 2 usage error; 3 an input or output could not be used (missing source, existing
output, unreadable store, interrupted job that does not match).
"""

from __future__ import annotations

import click

from .check_cli import COMMANDS as _CHECK
from .curate_cli import COMMANDS as _CURATE
from .export_cli import export_dataset
from .ingest_cli import COMMANDS as _INGEST
from .synth_cli import COMMANDS as _SYNTH
from .view_cli import COMMANDS as _VIEW


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="gkdata-gknet", prog_name="gkdata")
def cli() -> None:
    """gkdata: grasp datasets (Cornell, Jacquard) in one HDF5 store, and tools to inspect them.

    ingest / info / validate / show the store; build-ajd and review curate Jacquard into the AJD;
    check-grasps checks single grasps by geometry; render-gt draws GKNet's keypoint ground truth; synth writes synthetic datasets in the real
    formats; demo runs the whole pipeline on one (the README's main job).

    Exit codes: 0 success; 1 data failed a check (--strict, validate); 2 usage error;
    3 an input or output could not be used.
    """


for _command in (*_INGEST, *_SYNTH, *_VIEW, *_CURATE, *_CHECK):
    cli.add_command(_command)
cli.add_command(export_dataset)


def main() -> None:
    cli(prog_name="gkdata")


if __name__ == "__main__":
    main()
