"""The ``gknet`` command: thin click wrappers over gknet.

Exit codes: 0 success; 2 usage error; 3 an input could not be used (missing or unreadable store,
empty split).
"""

from __future__ import annotations

import json
import sys

import click

EXIT_OK, EXIT_USAGE, EXIT_IO = 0, 2, 3


def _fail(message: str, code: int) -> None:
    click.echo(f"gknet: error: {message}", err=True)
    sys.exit(code)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="gkdata-gknet", prog_name="gknet")
def cli() -> None:
    """gknet: train, evaluate and run GKNet, the grasp keypoint network (Xu, Chu and Vela).

    Available now: `gknet eval --oracle` (the representation's ceiling). Training, checkpoint
    evaluation and prediction land with the network.
    Exit codes: 0 success; 2 usage error; 3 an input could not be used.
    """


@cli.command("eval")
@click.option("--oracle", is_flag=True, help="Evaluate the ground truth itself through the real decoder and metric "
              "(required for now: checkpoint evaluation lands with the network).")
@click.option("--store", "store_path", required=True, type=click.Path(exists=True, dir_okay=False, path_type=str),
              help="Store to evaluate (gkdata ingest / build-ajd output).")
@click.option("--split", default="all", show_default=True, type=click.Choice(["all", "train", "val", "test"]),
              help="Samples to evaluate: object-wise hash split (image-wise without object ids), or all.")
@click.option("--preset", default=None, type=click.Choice(["cornell", "ajd"]),
              help="Decoder thresholds and class count from the paper. Default: cornell for Cornell stores, else ajd.")
@click.option("--input-size", default=None, type=click.IntRange(16, 4096),
              help="Square network input size; images are letterboxed to it. Default: 256 cornell, 512 ajd.")
@click.option("--height", default=None, type=float,
              help="Fixed height h of predicted rectangles, store pixels. Default: mean h of the train split.")
@click.option("--radius", default="corrected", show_default=True,
              help="Gaussian radius of the ground truth: corrected, legacy or fixed:N.")
@click.option("--no-orientation-filter", is_flag=True, help="Switch the orientation filter off (the paper's ablation).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object (per-sample rows included).")
def eval_cmd(oracle: bool, store_path: str, split: str, preset: str | None, input_size: int | None, height: float | None,
             radius: str, no_orientation_filter: bool, as_json: bool) -> None:
    """Rectangle-metric accuracy (top-1 and any-of-top-5) of a store split."""
    if not oracle:
        _fail("only --oracle is available until the network lands (no checkpoint evaluation yet)", EXIT_USAGE)
    from gkdata.store import StoreError, open_store
    from gknet.evaluate import evaluate_oracle

    try:
        store = open_store(store_path)
        rep = evaluate_oracle(store, split=split, preset=preset, input_size=input_size, height=height, radius=radius,
                              orientation_filter=not no_orientation_filter)
    except StoreError as exc:
        _fail(str(exc), EXIT_IO)
    except ValueError as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        click.echo(json.dumps(rep, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"oracle evaluation of {store_path} ({split})", show_header=False)
    for a, b in [
        ("samples", str(rep["samples"])),
        ("top-1 accuracy", f"{100 * rep['top1_accuracy']:.2f} %"),
        ("any-of-top-5 accuracy", f"{100 * rep['top5_accuracy']:.2f} %"),
        ("grasps / kept", f"{rep['grasps']} / {rep['kept_grasps']}"),
        ("dropped by collisions", f"{rep['dropped_collision']} ({100 * rep['collision_drop_rate']:.1f} %)"),
        ("dropped outside the map", str(rep["dropped_outside"])),
        ("fixed height h", f"{rep['height']:.2f} px ({rep['height_source']})"),
        ("preset, classes, input", f"{rep['decode']['preset']}, {rep['decode']['num_classes']}, {rep['render']['input_size'][0]} px"),
        ("failures", ", ".join(rep["failures"][:10]) + (" ..." if len(rep["failures"]) > 10 else "") or "none"),
        ("time", f"{rep['seconds']:.1f} s"),
    ]:
        t.add_row(a, b)
    Console().print(t)


def main() -> None:
    cli(prog_name="gknet")


if __name__ == "__main__":
    main()
