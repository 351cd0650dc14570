"""The ``gknet`` command (the trainer, evaluator and predictor arrive with the network issue)."""

from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="gkdata-gknet", prog_name="gknet")
def cli() -> None:
    """gknet: train, evaluate and run GKNet, the grasp keypoint network (Xu, Chu and Vela).

    No subcommands yet: training, evaluation and prediction land with the network issue.
    """


def main() -> None:
    cli(prog_name="gknet")


if __name__ == "__main__":
    main()
