"""``gkdata render-gt`` and ``gkdata show``: GKNet's keypoint ground truth, and a sample in rerun."""

from __future__ import annotations

from functools import partial

import click

from .common import (
    EXIT_IO,
    EXIT_USAGE,
    fail,
    guard_folder,
    guard_outputs,
    open_store_or_exit,
    print_json,
    print_rows,
    with_progress,
)

_fail = partial(fail, "gkdata")  # _fail(message, exit_code): the one error line, then exit


_open_store = partial(open_store_or_exit, "gkdata")


@click.command("render-gt")
@click.argument("store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "--classes",
    default=None,
    type=click.IntRange(1, 360),
    help="Orientation classes C. Default: the store's dataset preset, as gknet eval and train pick it: "
    "18 for a Cornell store, 36 for Jacquard / AJD.",
)
@click.option(
    "--stride",
    default=4,
    show_default=True,
    type=click.IntRange(1, 64),
    help="Output stride R of the heatmaps.",
)
@click.option(
    "--input-size",
    default=None,
    type=click.IntRange(16, 4096),
    help="Side of the square network input, pixels; each image is letterboxed to it through one affine "
    "(stored per sample). Default: the store's dataset preset: 256 for Cornell, 512 for Jacquard / AJD.",
)
@click.option(
    "--radius",
    default="corrected",
    show_default=True,
    help="Gaussian radius: corrected (CornerNet's fixed formula, min overlap 0.7, on the rectangle in heatmap "
    "pixels), legacy (GKNet's released code: CenterNet's formula, height fixed at 20 px), or fixed:N.",
)
@click.option(
    "--representation",
    default="lmrm",
    show_default=True,
    type=click.Choice(["lmrm", "tlbr", "tlbrori", "tlblbr", "lere"]),
    help="Keypoint representation (paper Table eodgr): lmrm (GKNet's, into /derived/targets), or tlbr, "
    "tlbrori, tlblbr, lere (each into /derived/targets_<name>; lere needs object masks).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
def render_gt(
    store: str,
    classes: int | None,
    stride: int,
    input_size: int | None,
    radius: str,
    as_json: bool,
    representation: str = "lmrm",
) -> None:
    """Render keypoint ground truth for every sample into STORE (/derived/targets).

    Collision-free mapping (first grasp in stored order wins, CONVENTIONS.md); a grasp that repeats
    an earlier one's lm and rm pixels and orientation class (a jaw-size variant) is counted as a
    duplicate, not a collision, and the collision rate is over the distinct grasps. The targets are
    kept in compact form (kept grasps' classes, peak indices, offsets, radii) with the settings
    that made them; heatmaps are re-drawn from them on demand. The store is rewritten atomically.
    """
    from gkdata.presets import preset_name_for_source
    from gkdata.render import render_store, settings_for_source
    from gkdata.store import StoreError, write_derived

    s = _open_store(store)
    try:
        settings = settings_for_source(
            s.source, num_classes=classes, input_size=input_size, stride=stride, radius=radius
        )
    except ValueError as exc:
        s.close()
        _fail(str(exc), EXIT_USAGE)
    preset = preset_name_for_source(s.source)
    import time

    t0 = time.perf_counter()
    if representation != "lmrm":
        _render_representation(s, store, representation, settings, preset, as_json)
        return
    try:
        arrays, attrs = with_progress(
            lambda cb: render_store(s, settings, progress=lambda d, n: cb("render", d, n)), quiet=as_json
        )
    except (StoreError, KeyError) as exc:  # a damaged store: nothing is written
        _fail(str(exc).strip("'\""), EXIT_IO)
    finally:
        s.close()
    try:
        write_derived(store, "targets", arrays, attrs)
    except (OSError, StoreError) as exc:  # a full disk, a read-only folder: the store is left as it was
        _fail(f"{store}: could not write the targets: {exc}", EXIT_IO)
    summary = dict(
        attrs["summary"],
        settings=attrs["settings"],
        preset=preset,
        seconds=round(time.perf_counter() - t0, 3),
        store=store,
    )
    if as_json:
        print_json(summary)
        return
    kp = summary["kept_per_image"]
    rows = [
        ("samples", str(summary["samples"])),
        ("grasps / kept", f"{summary['grasps']} / {summary['kept']}"),
        (
            "repeating another's keypoints",
            f"{summary['duplicate_keypoints']} (jaw-size variants: not collisions)",
        ),
        ("distinct grasps", str(summary["distinct_grasps"])),
        (
            "dropped by collisions",
            f"{summary['dropped_collision']} ({100 * summary['collision_drop_rate']:.1f} % of distinct grasps)",
        ),
        ("dropped outside the map", str(summary["dropped_outside"])),
        ("kept per image", f"min {kp['min']}, mean {kp['mean']:.1f}, max {kp['max']}"),
        (
            "settings",
            f"{settings.num_classes} classes, stride {settings.stride}, input {settings.input_size[0]}, "
            f"radius {radius}"
            + ("" if classes and input_size else f" (unset ones from the {preset} preset)"),
        ),
        ("time", f"{summary['seconds']:.1f} s"),
    ]
    print_rows(f"render-gt {store}", rows)


def _render_representation(s, store: str, name: str, settings, preset: str, as_json: bool) -> None:
    """render-gt for a representation other than LmRm: /derived/targets_<name>."""
    from gkdata.representations import MaskRequiredError
    from gkdata.representations.stored import derived_name, render_store_representation
    from gkdata.store import StoreError, write_derived

    try:
        arrays, attrs = with_progress(
            lambda cb: render_store_representation(
                s, name, settings, progress=lambda d, n: cb("render", d, n)
            ),
            quiet=as_json,
        )
    except MaskRequiredError as exc:  # the paper's N/A
        _fail(str(exc), EXIT_USAGE)
    except (StoreError, KeyError) as exc:
        _fail(str(exc).strip("'\""), EXIT_IO)
    finally:
        s.close()
    try:
        write_derived(store, derived_name(name), arrays, attrs)
    except (OSError, StoreError) as exc:
        _fail(f"{store}: could not write the targets: {exc}", EXIT_IO)
    summary = dict(
        attrs["summary"], representation=name, settings=attrs["settings"], preset=preset, store=store
    )
    if as_json:
        print_json(summary)
        return
    rows = [
        ("representation", f"{name} -> /derived/{derived_name(name)}"),
        ("samples", str(summary["samples"])),
        ("grasps / kept", f"{summary['grasps']} / {summary['kept']}"),
        ("repeating another's keypoints", str(summary["duplicate"])),
        (
            "dropped by collisions",
            f"{summary['collision']} ({100 * summary['collision_drop_rate']:.1f} % of distinct grasps)",
        ),
        ("dropped outside the map / no edge", f"{summary['outside']} / {summary['no_edge']}"),
    ]
    print_rows(f"render-gt {store}", rows)


@click.command()
@click.argument("store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option("--key", default=None, help="Sample key to show (default: the first sample).")
@click.option("--index", "index", default=None, type=int, help="Sample index to show (default: 0).")
@click.option(
    "--save",
    "save",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="Write a .rrd recording to open later with 'rerun FILE' (no display needed). Default, when no "
    "viewer option is given: STORE-KEY.rrd (the store's file name without .h5) in the current folder.",
)
@click.option("--web", is_flag=True, help="Serve the rerun web viewer on 127.0.0.1 only and wait for Ctrl-C.")
@click.option("--spawn", is_flag=True, help="Start a native rerun viewer (needs a display).")
@click.option(
    "--port",
    default=9090,
    show_default=True,
    type=click.IntRange(1, 65535),
    help="Web viewer port with --web.",
)
@click.option(
    "--grpc-port",
    default=9876,
    show_default=True,
    type=click.IntRange(1, 65535),
    help="Port of the data server behind the web viewer with --web (127.0.0.1 only).",
)
@click.option(
    "--gt",
    is_flag=True,
    help="Overlay the ground truth rendered by 'gkdata render-gt' (heatmaps, kept grasps).",
)
def show(
    store: str,
    key: str | None,
    index: int | None,
    save: str | None,
    web: bool,
    spawn: bool,
    port: int,
    grpc_port: int,
    gt: bool,
) -> None:
    """Show one sample in rerun: RGB, depth, mask, grasp rectangles and lm / rm / ct keypoints.

    Exactly one of --save, --web or --spawn; default --save STORE-KEY.rrd when none is given.
    A recording file appears only when complete: an interrupted run leaves none.
    """
    from gkdata.store import StoreError

    if sum(bool(x) for x in (save, web, spawn)) > 1:
        _fail("give only one of --save, --web, --spawn", EXIT_USAGE)
    if key is not None and index is not None:
        _fail("give --key or --index, not both", EXIT_USAGE)
    guard_outputs("gkdata", [("--save", save)], [("the store", store)], stores=[store])
    guard_folder("gkdata", "--save", save)
    s = _open_store(store)
    try:
        sample = s[key] if key is not None else s[index or 0]
    except (KeyError, IndexError) as exc:
        _fail(str(exc).strip('"'), EXIT_IO)
    except StoreError as exc:
        _fail(str(exc), EXIT_IO)
    from gkdata import viz

    overlay = None
    if gt:
        from gkdata.render import stored_targets

        try:
            overlay = stored_targets(s, sample.key)
        except LookupError as exc:
            _fail(str(exc).strip('"'), EXIT_IO)
    if not (save or web or spawn):
        save = f"{s.path.stem}-{sample.key}.rrd"
        guard_outputs("gkdata", [("the recording", save)], [("the store", store)], stores=[store])
    try:
        if save:
            from gkdata.outputs import atomic_path

            with atomic_path(save) as tmp:
                viz.show_sample(sample, store_name=s.path.stem, mode="save", path=tmp, gt=overlay)
        else:
            viz.show_sample(
                sample,
                store_name=s.path.stem,
                mode="web" if web else "spawn",
                web_port=port,
                grpc_port=grpc_port,
                gt=overlay,
            )
    except (OSError, RuntimeError) as exc:  # a full disk, a port taken, no viewer binary
        _fail(str(exc), EXIT_IO)
    if save:
        click.echo(f"wrote {save} (open it with: rerun {save})")


COMMANDS = [render_gt, show]
