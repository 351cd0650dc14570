"""``gkdata export``: a store written back as a dataset folder other programs read (gkdata.export).

Exit codes as ``gkdata``: 0 success; 2 usage error (an unknown key in --keys, a sample the format
cannot hold, a store inside the output); 3 an input or output could not be used (unreadable
store, existing output, a full disk).
"""

from __future__ import annotations

import os

import click

from .common import EXIT_IO, EXIT_USAGE, count, fail, print_json, with_progress

__all__ = ["export_dataset", "COMMANDS"]


@click.command("export")
@click.argument("store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "-o",
    "--out",
    required=True,
    type=click.Path(path_type=str),
    help="Folder to write (must not exist; its parent must). OUT appears only when complete: an interrupted export leaves nothing there.",
)
@click.option(
    "--format",
    "fmt",
    required=True,
    type=click.Choice(["jacquard", "cornell", "gknet-coco", "gknet-cornell"]),
    help="jacquard: DIR/<object>/<n>_<object>_{RGB.png, perfect_depth.tiff, stereo_depth.tiff, mask.png, "
    "grasps.txt} (GG-CNN / GR-ConvNet read it); cornell: DIR/<NN>/pcdNNNN{r.png, cpos.txt, cneg.txt, d.tiff} "
    "+ z.txt, backgroundMapping.txt, backgrounds/; gknet-coco: the GKNet release's "
    "<split>/grasps_<split>2018/*.png + instances_grasps_<split>2018_filter.json; gknet-cornell: the GKNet "
    "release's Cornell/rgd_5_5_5_corner_p_full/data/{Images/*.png, Annotations/*.txt, ImageSets/{train,val,test}.txt} "
    "(its --dataset_dir is OUT).",
)
@click.option(
    "--keys",
    "keys_file",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Export only the keys listed in this file (one per line; blank lines and # comments ignored; "
    "a text file of at most 64 MB). Default: every sample.",
)
@click.option(
    "--split",
    default=None,
    type=click.Choice(["train", "val", "test"]),
    help="Export only this object-wise split (the same split gknet train uses). Default: all splits.",
)
@click.option(
    "--size",
    default=None,
    type=click.IntRange(16, 8192),
    help="Letterbox every sample to SIZE x SIZE on the way out (image, depths, mask and grasps through one "
    "affine). Default: the store's size. GG-CNN / GR-ConvNet's Jacquard loaders assume 1024.",
)
@click.option(
    "--workers",
    default=2,
    show_default=True,
    type=click.IntRange(1, 16),
    help="Samples encoded and written at once (more: faster on many cores); the files are the same for any number.",
)
@click.option(
    "--overwrite", is_flag=True, help="Replace OUT when it holds an earlier export (default: refuse)."
)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print the report as one JSON object (schemas/export-report.schema.json), with 'written' as the "
    "number of files: the list of every file written is in OUT/gkdata-export.json.",
)
def export_dataset(
    store: str,
    out: str,
    fmt: str,
    keys_file: str | None,
    split: str | None,
    size: int | None,
    workers: int,
    overwrite: bool,
    as_json: bool,
) -> None:
    """Write STORE as a dataset folder in a format other programs read as it is.

    Ingesting a jacquard or cornell export gives back the store's keys, object ids, arrays and
    grasps (to the text files' float32 precision). The report is printed and also written as
    OUT/gkdata-export.json. To train GG-CNN or GR-ConvNet on an AJD: --format jacquard --size 1024
    (their Jacquard loaders scale grasps by output_size / 1024 and glob OUT/*/*_grasps.txt).
    """
    from gkdata.export import ExportError, ExportOptions, export, printed_report
    from gkdata.store import StoreError

    opts = ExportOptions(
        store=store,
        out=out,
        fmt=fmt,
        keys_file=keys_file,
        split=split,
        size=size,
        overwrite=overwrite,
        workers=workers,
    )
    try:
        report = with_progress(lambda cb: export(opts, progress=cb), quiet=as_json)
    except ExportError as exc:
        fail("gkdata", str(exc), EXIT_IO if exc.io else EXIT_USAGE)
    except StoreError as exc:
        fail("gkdata", str(exc), EXIT_IO)
    except OSError as exc:
        what = (
            f"{exc.strerror}, writing {os.path.basename(exc.filename)}"
            if exc.filename and exc.strerror
            else None
        )
        fail(
            "gkdata",
            f"{out}: could not write the export ({what or exc.strerror or exc}); nothing was left there",
            EXIT_IO,
        )
    if as_json:
        print_json(printed_report(report))
    else:
        click.echo(
            f"exported {count(report['samples'], 'sample')} ({count(report['grasps'], 'grasp')}) as {fmt} to {report['output']} "
            f"in {report['seconds']:.1f} s ({report['images_per_second']:.1f} images/s)"
        )
        for note in report["notes"]:
            click.echo(f"note: {note}")


COMMANDS = [export_dataset]
