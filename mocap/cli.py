"""The ``mocap`` command.

Exit codes: 0 success; 2 bad input (a file, option or sequence that cannot be used — the
message says what to fix); 3 the run finished but some frames failed and were held (see
summary.json); 1 an unexpected error.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Markerless silhouette-based multi-view motion capture (Rosenhahn et al.).")

log = logging.getLogger("mocap")

EXIT_BAD_INPUT = 2
EXIT_FRAMES_FAILED = 3
EXIT_NO_START = 4  # mocap batch: some sequences had no start and were not tracked

_BUNDLED_BVH = Path(__file__).parent / "data" / "cmu_14_14_jumping_jacks.bvh"


def _setup_logging(out: Path | None, quiet: bool) -> None:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    log.setLevel(logging.INFO)
    log.handlers.clear()
    if not quiet:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(h)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        fh = logging.FileHandler(out / "mocap.log", mode="a")
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(fh)


def _fail(msg: str, code: int = EXIT_BAD_INPUT):
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _parse_range(text: Optional[str]):
    """'a:b' (b exclusive), 'a:' or 'n' -> a slice over the sequence's frames."""
    if text is None:
        return None
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            return slice(int(a) if a else None, int(b) if b else None)
        return slice(0, int(text))
    except ValueError:
        _fail(f"--frames must look like 'start:stop' or a count, got {text!r}")


def _progress(quiet: bool, total: int, desc: str):
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, disable=quiet, unit="frame", file=sys.stderr)

    def cb(i, n):
        bar.n = i
        bar.refresh()
        if i >= n:
            bar.close()

    return cb


def _load_init(init_joints, init_pose, init_from_truth, seq, model):
    if sum(x is not None and x is not False for x in (init_joints, init_pose, init_from_truth or None)) > 1:
        _fail("give only one of --init-joints, --init-pose, --init-from-truth")
    if init_pose is not None:
        try:
            data = np.load(init_pose)
            M = np.asarray(data["M"], float)
            theta = np.asarray(data["theta"], float)
        except (OSError, KeyError, ValueError) as exc:
            _fail(f"--init-pose {init_pose}: cannot read M and theta from it ({exc}); pass a pose.npz "
                  "written by 'mocap track' or an .npz with arrays M (4x4) and theta (J,)")
        M = M[0] if M.ndim == 3 else M
        theta = theta[0] if theta.ndim == 2 else theta
        if not (np.all(np.isfinite(M)) and np.all(np.isfinite(theta))):
            _fail(f"--init-pose {init_pose}: the pose contains NaN or inf; fix or regenerate the file")
        if theta.shape != (model.n_joints,):
            _fail(f"--init-pose {init_pose}: theta has {theta.shape} values, model {model.name!r} "
                  f"needs {model.n_joints}")
        return (M, theta)
    if init_joints is not None:
        from .io.keypoints import KeypointError, choose_convention, read_keypoints, to_world

        try:
            joints, frames, _ = read_keypoints(init_joints)
        except KeypointError as exc:
            _fail(f"--init-joints: {exc}")
        if init_joints.suffix.lower() == ".trc":  # another system's axes: the ones the cameras see
            axes, seen = choose_convention(joints, cameras=seq.cameras)
            if not seen > 0.5:
                _fail(f"--init-joints {init_joints}: in no axis convention do the cameras see its points "
                      f"(best {axes}: {seen:.0%} in view); is it of this recording and calibration?")
            log.info(f"--init-joints {init_joints.name}: axes {axes} ({seen:.0%} of its points in view)")
            joints = to_world(joints, axes)
        # the row of the first tracked frame (a file of the whole recording, --frames cut)
        rows = np.flatnonzero(frames == int(seq.frame_numbers[0]))
        row = int(rows[0]) if rows.size else 0
        first = {k: v[row] for k, v in joints.items() if np.all(np.isfinite(v[row]))}
        if not first:
            _fail(f"--init-joints {init_joints}: no finite joint centre in frame {int(frames[row])}")
        return first
    if init_from_truth:
        if seq.ground_truth_joints is None:
            _fail("--init-from-truth: the sequence has no ground_truth/joints.csv")
        return None
    return "auto"


@app.command()
def synth(
    bvh: Path = typer.Argument(..., help="BVH motion file (retargeted onto the model)."),
    out: Path = typer.Option(..., "--out", "-o", help="Sequence folder to write."),
    model: str = typer.Option("full_body", help="Body model that is rendered."),
    resolution: str = typer.Option("full", help="Model resolution: 'full' or 'paper'."),
    cameras: int = typer.Option(4, help="Number of cameras on the ring."),
    radius: float = typer.Option(4.0, help="Ring radius, metres."),
    width: int = typer.Option(656, help="Image width, pixels."),
    height: int = typer.Option(490, help="Image height, pixels."),
    fps: float = typer.Option(30.0, help="Frame rate of the sequence (the BVH is resampled)."),
    frames: Optional[int] = typer.Option(None, help="Number of frames (default: the whole motion)."),
    background: str = typer.Option("plain", help="'plain', 'noise' or an image file."),
    noise: float = typer.Option(0.0, help="Gaussian pixel noise, grey levels."),
    blur: float = typer.Option(0.0, help="Gaussian blur sigma, pixels."),
    flicker: float = typer.Option(0.0, help="Brightness flicker, relative gain amplitude."),
    corrupt: float = typer.Option(0.0, help="Fraction of corrupted images (paper Fig. 33)."),
    empty_frames: int = typer.Option(0, help="Also write this many images of the empty scene per camera "
                                     "(background/<cam>/), as a lab records before a session."),
    seed: int = typer.Option(0, help="Random seed (the sequence is reproducible from it)."),
    scale: float = typer.Option(1.0, help="Subject of another build: the model scaled uniformly by this."),
    girth: float = typer.Option(1.0, help="... every segment this much thicker about its bone axis."),
    limb_length: float = typer.Option(1.0, help="... arms and legs (upper and lower) this much longer."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress output."),
):
    """Write a synthetic sequence with ground truth from a BVH motion."""
    from .synth import synthesize

    _setup_logging(out, quiet)
    try:
        if not 0.2 < scale < 5.0:
            raise ValueError(f"--scale {scale}: a body scale must be within 0.2 .. 5")
        if (scale, girth, limb_length) != (1.0, 1.0, 1.0):
            from .model import load_model
            from .model.ik import reshape_model, scale_model

            body = load_model(model, resolution=resolution)
            limbs = {s: limb_length for s in body.segment_names
                     if s.split("_", 1)[-1] in ("upperarm", "forearm", "thigh", "shank")}
            model = scale_model(reshape_model(body, lengths=limbs, girth=girth), scale)
        res = synthesize(out, bvh=bvh, model=model, resolution=resolution, n_cameras=cameras,
                         radius=radius, size=(width, height), fps=fps, frames=frames,
                         background=background, noise=noise, blur=blur, flicker=flicker,
                         corrupt_fraction=corrupt, empty_frames=empty_frames, seed=seed)
    except (ValueError, OSError) as exc:
        _fail(str(exc))
    log.info(f"wrote {res.n_frames} frames x {len(res.cameras)} cameras to {res.path}")


def _track(seq_path, out, model_name, device, frames, cameras, use_masks, init_joints,
           init_pose, init_from_truth, iterations, skinning, quiet, facing=None, background_model=True,
           learn_background=False, fit_build=True):
    from . import open_sequence
    from .model import load_model
    from .tracker import Tracker, TrackerConfig

    cams = [c.strip() for c in cameras.split(",")] if cameras else None
    seq = open_sequence(seq_path, cameras=cams, frames=_parse_range(frames), use_masks=use_masks)
    model = load_model(model_name, skinning=skinning)
    init = _load_init(init_joints, init_pose, init_from_truth, seq, model)
    config = TrackerConfig(iterations=iterations, background_model=background_model,
                           background_learn=learn_background, fit_build=fit_build)
    tracker = Tracker(model, seq.cameras, config=config, device=device)
    if isinstance(init, str):
        init = tracker.auto_initial_pose(seq, facing=facing)
    how = "given masks" if use_masks else "segmentation"
    if not use_masks and background_model:
        empty = seq.background_images(max_images=1) is not None
        sampled = not empty and config.background_from_frames
        if empty or learn_background or sampled:
            how += ", background model from " + " and ".join(
                (["background/"] if empty else []) + (["frames sampled over the sequence"] if sampled else [])
                + (["the tracked frames"] if learn_background else []))
    log.info(f"tracking {seq.n_frames} frames of {len(seq.cameras)} cameras with {model.name} "
             f"({model.n_dofs} DOF) on {device}, {how}")
    t0 = time.perf_counter()
    res = tracker.track(seq, init=init, out=out, progress=_progress(quiet, seq.n_frames, "track"))
    dt = time.perf_counter() - t0
    if res.build:
        parts = [f"{kind} {seg} x{f:.2f}" for kind, fs in res.build.items() for seg, f in fs.items()
                 if f != 1.0 and not seg.startswith("r_")]
        log.info("subject's build (left and right alike): " + ", ".join(parts))
    log.info(f"tracked {len(res.frames)} frames in {dt:.1f} s ({len(res.frames) / dt:.2f} frames/s); "
             f"results in {out}")
    return seq, model, res


# the background options of track and batch
_BACKGROUND_MODEL = typer.Option(True, "--background-model/--no-background-model",
                                 help="When segmenting, use the per-pixel background of each static camera from "
                                      "the sequence's background/<cam>/ images of the empty scene.")
_LEARN_BACKGROUND = typer.Option(False, "--learn-background",
                                 help="... and learn it further from the tracked frames (also without background/).")


@app.command()
def track(
    seq: Path = typer.Argument(..., help="Sequence folder (calibration.toml, images/ or videos/, ...)."),
    out: Path = typer.Option(..., "--out", "-o", help="Results folder to write."),
    model: str = typer.Option("full_body", help="'full_body' (the default: the whole person in view), "
                              "'upper_torso', 'lower_body' or a model file."),
    device: str = typer.Option("cpu", help="Warp device: 'cpu' or 'cuda:0'."),
    frames: Optional[str] = typer.Option(None, help="Frame range 'start:stop' (stop exclusive) or a count."),
    cameras: Optional[str] = typer.Option(None, help="Comma-separated camera subset (default: all)."),
    use_masks: bool = typer.Option(False, "--use-masks", help="Use the sequence's masks/ instead of segmenting."),
    init_joints: Optional[Path] = typer.Option(None, help="joints.csv, or another system's .trc (Pose2Sim, OpenSim), whose first tracked frame gives the start (IK)."),
    init_pose: Optional[Path] = typer.Option(None, help="pose .npz (M, theta) of the first frame."),
    init_from_truth: bool = typer.Option(False, "--init-from-truth", help="Start from ground_truth/joints.csv."),
    iterations: int = typer.Option(40, help="ICP iterations per frame."),
    skinning: str = typer.Option("blend", help="'blend' (linear blend skinning) or 'rigid' segments."),
    facing: Optional[str] = typer.Option(None, help="Automatic start: a camera the subject faces in the "
                                         "first frame (silhouettes barely tell front from back)."),
    background_model: bool = _BACKGROUND_MODEL,
    learn_background: bool = _LEARN_BACKGROUND,
    fit_build: bool = typer.Option(True, "--fit-build/--template-build",
                                   help="Fit the subject's girth and limb lengths to the first frame's silhouettes "
                                        "(written to summary.json), or track with the template's build."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars or log on the terminal."),
):
    """Track a sequence and write joints.csv, angles.csv, pose.npz, motion files and summary.json.

    Without --init-* the start is found automatically (see Tracker.auto_initial_pose)."""
    _setup_logging(out, quiet)
    try:
        _, _, res = _track(seq, out, model, device, frames, cameras, use_masks, init_joints,
                           init_pose, init_from_truth, iterations, skinning, quiet, facing, background_model,
                           learn_background, fit_build)
    except (ValueError, OSError) as exc:
        _fail(str(exc))
    if np.any(res.diagnostics["failed"]):
        log.warning(f"{int(np.sum(res.diagnostics['failed']))} frames failed and were held; see summary.json")
        raise typer.Exit(EXIT_FRAMES_FAILED)


@app.command()
def batch(
    seqs: list[Path] = typer.Argument(..., help="Sequence folders recorded with one camera rig (one calibration)."),
    out_root: Path = typer.Option(..., "--out-root", "-o", help="Folder that receives one results folder per sequence."),
    slots: int = typer.Option(16, help="Sequences tracked together (the batch size of every launch)."),
    model: str = typer.Option("full_body", help="'full_body', 'upper_torso', 'lower_body' or a model file."),
    device: str = typer.Option("cpu", help="Warp device: 'cpu' or 'cuda:0' (batching pays off on a GPU)."),
    use_masks: bool = typer.Option(False, "--use-masks", help="Use the sequences' masks/ instead of segmenting."),
    init_from_truth: bool = typer.Option(False, "--init-from-truth", help="Start each from its ground_truth/joints.csv."),
    iterations: int = typer.Option(40, help="ICP iterations per frame."),
    skinning: str = typer.Option("blend", help="'blend' (linear blend skinning) or 'rigid' segments."),
    background_model: bool = _BACKGROUND_MODEL,
    learn_background: bool = _LEARN_BACKGROUND,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars or log on the terminal."),
):
    """Track many sequences of one rig headless, SLOTS at a time (mocap.BatchTracker).

    Each sequence's results go to OUT_ROOT/<its folder name>/ (the layout of 'mocap track'),
    written as it goes; starts are found automatically unless --init-from-truth. A sequence
    without a start (see mocap track) is left out and named, the others are tracked, and
    the exit status is 4."""
    from . import open_sequence
    from .batch import BatchTracker
    from .model import load_model
    from .tracker import TrackerConfig

    _setup_logging(out_root, quiet)
    try:
        opened = [open_sequence(p, use_masks=use_masks) for p in seqs]
        mdl = load_model(model, skinning=skinning)
        names, outs = set(), []
        for p in seqs:
            name = Path(p).resolve().name
            k, base = 1, name
            while name in names:
                k, name = k + 1, f"{base}-{k + 1}"
            names.add(name)
            outs.append(out_root / name)
        if init_from_truth:
            missing = [str(p) for p, s in zip(seqs, opened) if s.ground_truth_joints is None]
            if missing:
                _fail(f"--init-from-truth: no ground_truth/joints.csv in {', '.join(missing)}")
        inits = None if init_from_truth else ["auto"] * len(opened)
        bt = BatchTracker(mdl, opened[0].cameras, slots=min(slots, len(opened)),
                          config=TrackerConfig(iterations=iterations, background_model=background_model,
                                               background_learn=learn_background),
                          device=device)
        total = sum(s.n_frames for s in opened)
        log.info(f"tracking {len(opened)} sequences ({total} frames) with {mdl.name} on {device}, "
                 f"{bt.slots} at a time, {'given masks' if use_masks else 'segmentation'}")
        t0 = time.perf_counter()
        results = bt.track(opened, inits=inits, use_masks=use_masks, outs=outs,
                           progress=_progress(quiet, total, "batch"))
        dt = time.perf_counter() - t0
    except (ValueError, OSError) as exc:
        _fail(str(exc))
    log.info(f"tracked {total} frames in {dt:.1f} s ({total / dt:.2f} frames/s); results in {out_root}")
    for i, msg in sorted(bt.start_errors.items()):
        log.error(f"{seqs[i]}: not tracked: {msg}")
    failed = {str(o): int(np.sum(r.diagnostics["failed"])) for o, r in zip(outs, results)
              if r is not None and np.any(r.diagnostics["failed"])}
    if failed:
        log.warning(f"frames failed and were held: {failed}; see each summary.json")
    if bt.start_errors:
        raise typer.Exit(EXIT_NO_START)
    if failed:
        raise typer.Exit(EXIT_FRAMES_FAILED)


@app.command("eval")
def eval_(
    out: Path = typer.Argument(..., help="Results folder (or joints.csv) of 'mocap track'."),
    truth: Path = typer.Option(..., "--truth", help="Sequence folder with ground_truth/, a joints.csv, or another "
                               "system's .trc (Pose2Sim, OpenSim: names like LElbow mapped, axes found)."),
    truth_offset: int = typer.Option(0, "--truth-offset", help="Added to the truth's frame numbers."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the errors as JSON."),
):
    """Joint-centre errors (mm) and anatomical angle errors (degrees) against ground truth
    or another system's keypoints."""
    from .evaluate import evaluate, format_errors

    t = truth / "ground_truth" if (truth / "ground_truth").is_dir() else truth
    try:
        errors = evaluate(out, t, truth_offset=truth_offset)
    except (ValueError, OSError) as exc:
        _fail(str(exc))
    typer.echo(format_errors(errors))
    if json_out is not None:
        json_out.write_text(json.dumps(errors, indent=2, default=float))


@app.command()
def render(
    out: Path = typer.Argument(..., help="Results folder of 'mocap track'."),
    seq: Path = typer.Option(..., "--seq", help="The sequence that was tracked."),
    frames: int = typer.Option(6, help="Frames in the contact sheet."),
    video: bool = typer.Option(True, help="Write an overlay video per camera (overlay_<cam>.mp4); --no-video skips it."),
):
    """Overlay contact sheet (and videos) of the tracked model (red) on the images with the
    silhouettes it was fitted to (green: given masks, or the segmentation that 'mocap track'
    saved), and angle plots."""
    from . import open_sequence
    from .tracker import TrackResult
    from .viz import overlay_contact_sheet, overlay_images, plot_angles

    _setup_logging(None, False)
    try:
        res = TrackResult.load(out)
        s = open_sequence(seq, cameras=res.camera_names)
        model = res.subject_model()
    except (ValueError, OSError, KeyError) as exc:
        _fail(str(exc))
    sil = out / "silhouettes" if (out / "silhouettes").is_dir() else None
    p = overlay_contact_sheet(s, res, model, out / "overlay.png", n_frames=frames, silhouette_dir=sil)
    q = plot_angles(res, out / "angles.png", truth_joints=s.ground_truth_joints)
    log.info(f"wrote {p} and {q}")
    if video:
        import cv2

        writers = {}
        for i in range(len(res.frames)):
            imgs = overlay_images(s, res, model, i, silhouette_dir=sil)
            for c, name in enumerate(s.camera_names):
                if name not in writers:
                    h, w = imgs[c].shape[:2]
                    writers[name] = cv2.VideoWriter(str(out / f"overlay_{name}.mp4"),
                                                    cv2.VideoWriter_fourcc(*"mp4v"), res.fps, (w, h))
                writers[name].write(cv2.cvtColor(imgs[c], cv2.COLOR_RGB2BGR))
        for w in writers.values():
            w.release()
        log.info(f"wrote {len(writers)} overlay videos to {out}")


@app.command()
def demo(
    out: Path = typer.Option(Path("mocap-demo"), "--out", "-o", help="Folder for the sequence and results."),
    frames: int = typer.Option(24, help="Frames to synthesise and track (30 fps)."),
    model: str = typer.Option("full_body", help="Model to track with."),
    device: str = typer.Option("cpu", help="Warp device: 'cpu' or 'cuda:0'."),
    iterations: int = typer.Option(40, help="ICP iterations per frame."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Less output."),
):
    """Built-in default: synthesise a 4-camera sequence from the bundled MakeHuman body and a
    bundled real CMU motion (jumping jacks), track it, print errors and speed, and write the
    results with an overlay contact sheet and angle plots."""
    from .evaluate import evaluate, format_errors
    from .synth import synthesize
    from .viz import overlay_contact_sheet, plot_angles

    _setup_logging(out, quiet)
    t0 = time.perf_counter()
    seq_dir, res_dir = out / "sequence", out / "results"
    log.info(f"synthesising {frames} frames of {_BUNDLED_BVH.name} into {seq_dir} ...")
    synthesize(seq_dir, bvh=_BUNDLED_BVH, frames=frames, background="noise", seed=0)
    seq, mdl, res = _track(seq_dir, res_dir, model, device, None, None, True, None, None, True,
                           iterations, "blend", quiet)
    errors = evaluate(res_dir, seq_dir / "ground_truth")
    overlay_contact_sheet(seq, res, mdl, res_dir / "overlay.png")
    plot_angles(res, res_dir / "angles.png", truth_joints=seq.ground_truth_joints)
    secs = np.asarray(res.diagnostics["seconds"], float)
    typer.echo(format_errors(errors))
    typer.echo(f"speed: {len(secs) / secs.sum():.2f} frames/s tracking on {device} "
               f"({1000 * np.median(secs):.0f} ms per frame of {len(seq.cameras)} cameras); "
               f"whole demo {time.perf_counter() - t0:.0f} s")
    typer.echo(f"results: {res_dir} (joints.csv, angles.csv, motion.bvh, motion.json, markers.trc, angles.mot, "
               f"overlay.png, angles.png)")


def main():
    app()


if __name__ == "__main__":
    main()
