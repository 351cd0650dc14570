"""The ``gknet`` command: thin click wrappers over gknet, one module per topic (train_cli, cv_cli,
eval_cli, report_cli, predict_cli, pick_cli, deploy_cli, models_cli); this module is the group.

Exit codes: 0 success; 2 usage error; 3 an input could not be used (missing or unreadable store,
checkpoint or image, empty split); 4 training stopped (NaN / inf loss).
"""

from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="gkdata-gknet", prog_name="gknet")
@click.pass_context
def cli(ctx: click.Context) -> None:
    """gknet: train, evaluate and run GKNet, the grasp keypoint network (Xu, Chu and Vela).

    train on a gkdata store (AJD or Cornell; --recipe for the paper's protocols), cv (k-fold
    cross-validation), eval (a checkpoint, or with --oracle the ground truth itself, on a split),
    report (our results beside the paper's tables), predict (a checkpoint on an image), pick (the grasp
    to execute, with 6-DoF poses given a camera), export (network + decoder in one file for torch
    alone), import-official (a GKNet release checkpoint), archs (the networks), suggest (a
    checkpoint's grasps for every image of a store, matched against its annotations).
    Exit codes: 0 success; 2 usage error; 3 an input could not be used; 4 training stopped (NaN loss).
    """
    from gknet.bad_samples import collect_bad_samples  # torch-free

    log = ctx.with_resource(collect_bad_samples())  # samples skipped as bad: one line at the end

    def summary() -> None:
        line = log.summary()
        if line is not None:
            click.echo(f"gknet: warning: {line}", err=True)

    ctx.call_on_close(summary)


from .cv_cli import COMMANDS as _CV_COMMANDS  # noqa: E402  (cv)
from .deploy_cli import COMMANDS as _DEPLOY_COMMANDS  # noqa: E402  (export)
from .eval_cli import COMMANDS as _EVAL_COMMANDS  # noqa: E402  (eval)
from .models_cli import COMMANDS as _MODEL_COMMANDS  # noqa: E402  (import-official, archs)
from .pick_cli import COMMANDS as _PICK_COMMANDS  # noqa: E402  (pick)
from .predict_cli import COMMANDS as _PREDICT_COMMANDS  # noqa: E402  (predict)
from .report_cli import COMMANDS as _REPORT_COMMANDS  # noqa: E402  (report)
from .suggest_cli import COMMANDS as _SUGGEST_COMMANDS  # noqa: E402  (suggest)
from .train_cli import COMMANDS as _TRAIN_COMMANDS  # noqa: E402  (train)

for _command in (
    *_TRAIN_COMMANDS,
    *_EVAL_COMMANDS,
    *_MODEL_COMMANDS,
    *_PICK_COMMANDS,
    *_PREDICT_COMMANDS,
    *_DEPLOY_COMMANDS,
    *_REPORT_COMMANDS,
    *_CV_COMMANDS,
    *_SUGGEST_COMMANDS,
):
    cli.add_command(_command)


def main() -> None:
    cli(prog_name="gknet")


if __name__ == "__main__":
    main()
