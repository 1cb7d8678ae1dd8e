"""The tracking loop on a small synthetic sequence (given masks)."""

import dataclasses
import warnings

import cv2
import numpy as np
import pytest
import warp as wp

import mocap
from _sequences import CorruptedMask, UnreadableMasks
from mocap.model import pose
from mocap.tracker import Tracker, TrackerConfig, TrackerError, TrackResult

BVH = mocap.__file__.replace("__init__.py", "data/cmu_14_14_jumping_jacks.bvh")
# a tracked frame is lost when a joint centre is this far off (issue 6)
LOST_MM = 100.0


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq")
    mocap.synthesize(out, bvh=BVH, frames=4, size=(328, 245), resolution="paper", seed=3)
    return out


def _errors_mm(res, seq):
    gt = seq.ground_truth_joints
    return np.array([[1000 * np.linalg.norm(res.centres[i, j] - gt[n][f]) for j, n in enumerate(res.centre_names)]
                     for i, f in enumerate(res.frames)])


def test_tracks_synthetic_sequence_with_given_masks(seq_dir, tmp_path):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("full_body")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=20), device="cpu")
    res = tr.track(seq, out=tmp_path / "out")
    err = _errors_mm(res, seq)
    assert err.max() < LOST_MM
    assert err.mean() < 12.0  # half-resolution images: contour pixels are ~4 mm at the subject
    assert np.all(res.diagnostics["iou"] > 0.9)
    # the results folder reads back and evaluates
    for name in ("joints.csv", "angles.csv", "pose.npz", "summary.json", "markers.trc", "angles.mot", "motion.bvh",
                 "motion.json"):
        assert (tmp_path / "out" / name).is_file(), name
    back = TrackResult.load(tmp_path / "out")
    np.testing.assert_allclose(back.theta, res.theta)
    e = mocap.evaluate(tmp_path / "out", seq_dir / "ground_truth")
    assert e["overall_mm"]["mean"] == pytest.approx(err.mean(), rel=1e-3)


def _successes(seq, model, lowpass, starts, rng):
    """Whether each of ``starts`` random starts (every joint 15 deg off the first frame's
    pose) converges to a mean joint error under 30 mm."""
    cfg = TrackerConfig(iterations=25, lowpass=lowpass, sampling=False)
    tr = Tracker(model, seq.cameras, config=cfg, device="cpu")
    M0, th0 = tr.initial_pose(seq, None, 0)
    masks = seq.masks(0)
    truth = {n: v[0] for n, v in seq.ground_truth_joints.items()}
    names = [n for n in model.centre_names if n in truth]
    ok = []
    lim = model.joint_limits
    for k in range(starts):
        th = np.clip(th0 + np.radians(15.0) * rng.choice([-1.0, 1.0], model.n_joints), lim[:, 0], lim[:, 1])
        M, theta, _ = tr.track_frame(M0, th, masks=masks)
        c = pose(model, M, theta).centres
        ok.append(np.mean([np.linalg.norm(c[model.centre_names.index(n)] - truth[n]) for n in names]) < 0.03)
    return np.array(ok)


def test_lowpass_schedule_is_not_worse(seq_dir):
    """The low-pass schedule against none, from the same 24 fixed random starts. The two
    rates differ by sampling noise alone (bench/README: 24 % against 20 % over 50 starts at
    full size, 23 % against 33 % over 30 starts on a re-render of the same frame; 26 / 72
    against 25 / 72 over three seeds of this test), so the starts are compared in pairs: the
    starts only the unfiltered ICP brought home may outnumber those only the schedule did
    by two standard errors of that difference (McNemar's, sqrt of the discordant pairs); a
    schedule that hurt convergence (8 such starts against none) would fail it."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    n = 24
    with_lp = _successes(seq, model, True, n, np.random.default_rng(5))
    without = _successes(seq, model, False, n, np.random.default_rng(5))
    only_lp, only_none = int(np.sum(with_lp & ~without)), int(np.sum(without & ~with_lp))
    assert only_none - only_lp <= 2.0 * np.sqrt(only_lp + only_none), (with_lp.mean(), without.mean())


def test_corrupted_camera_is_skipped(seq_dir):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("full_body")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=10, sampling=False), device="cpu")
    M0, th0 = tr.initial_pose(seq, None, 0)
    masks = seq.masks(0).copy()
    masks[1] = np.roll(masks[1], 60, axis=1)  # a row-shifted, garbage silhouette
    masks[1, :40, :] = 255
    _, _, info = tr.track_frame(M0, th0, masks=masks)
    assert info["cameras_used"].tolist() == [True, False, True, True]


def test_corrupted_camera_in_the_first_tracked_frame_is_skipped(seq_dir):
    """A camera whose silhouette is shifted sideways in frame 1 agrees with the prediction
    far less than the other three do, though above ``camera_min_iou``; with only the start
    frame behind it, it must still be left out, and the model must not follow it."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=15, sampling=False), device="cpu")
    bad = CorruptedMask(seq, 1, 2, 12)
    res = tr.track(bad, frames=[0, 1, 2])
    pred = res.diagnostics["prediction_iou"][1]
    assert pred[2] > tr.config.camera_min_iou and pred[2] < np.median(pred) - 0.2, pred
    assert res.diagnostics["cameras_used"][1].tolist() == [True, True, False, True]
    assert _errors_mm(res, seq).max() < 25.0


def test_bad_initial_pose_raises(seq_dir):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    tr = Tracker(model, seq.cameras, device="cpu")
    theta = np.zeros(model.n_joints)
    theta[3] = np.nan
    with pytest.raises(TrackerError, match="NaN"):
        tr.track(seq, init=(np.eye(4), theta))
    with pytest.raises(TrackerError, match="joint centres"):
        tr.track(seq, init={"pelvis": np.zeros(3)})


def test_icp_iteration_captures_as_cuda_graph(seq_dir):
    if not wp.is_cuda_available():
        pytest.skip("CUDA graph capture needs a CUDA device")
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    results = []
    for graph in (False, True, False):
        tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=12, cuda_graph=graph,
                                                              sampling=False), device="cuda:0")
        M0, th0 = tr.initial_pose(seq, None, 0)
        M, theta, _ = tr.track_frame(M0, th0, masks=seq.masks(0))
        results.append(pose(model, M, theta).centres)
        if graph:
            assert tr._schedule is not None and tr._schedule.graphs
            assert tr.capture_iteration() is not None  # one iteration alone captures too
    # float32 atomics reduce in another order between runs, and the ICP carries that into
    # the weakly observed joints: the graph agrees with eager launches as two eager runs do
    spread = np.abs(results[0] - results[2]).max()
    assert np.abs(results[0] - results[1]).max() <= 3 * spread + 2e-3


def test_schedule_graph_launches_equal_the_iteration_loop(seq_dir, device):
    """What the frame's CUDA graph holds (level copies, rays, iterations), launched on its
    own, equals the frame's ICP (``_icp``: the same launches with the CPU's stop test)."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    cfg = TrackerConfig(iterations=12, tol=0.0, sampling=False, cuda_graph=False)
    masks = seq.masks(1)
    out = []
    for path in ("loop", "ops", "loop"):
        tr = Tracker(model, seq.cameras, config=cfg, device=device)
        M0, th0 = tr.initial_pose(seq, None, 0)
        tr._upload_pose(M0, th0)
        tr.theta_prior.assign(tr.theta)
        tr.M_R_prior.assign(tr.M_R)
        tr.M_t_prior.assign(tr.M_t)
        if path == "loop":
            assert tr._icp(masks, cfg.iterations) == cfg.iterations
        else:
            sched, levels, lv = tr._contour_levels(masks, cfg.iterations)
            g = tr.schedule_graph()
            g.upload(lv)
            g.ops(sched, levels)
        out.append(pose(model, *tr._download_pose()).centres)
    if device == "cpu":
        np.testing.assert_allclose(out[0], out[1], atol=1e-6)
    else:
        # CUDA's float32 atomics sum in any order and the ICP, which never settles on its
        # weakly observed joints, carries that into millimetres: two runs of the loop
        # differed by 0.28 mm (H100, full size) and by 0.01 mm in another run whose graph
        # launches then differed by 1.7 mm. The same errors as far as two loops agree.
        gt = seq.ground_truth_joints
        err = [np.mean([np.linalg.norm(c[j] - gt[n][1]) for j, n in enumerate(model.centre_names)]) for c in out]
        assert abs(err[1] - err[0]) <= 2 * abs(err[2] - err[0]) + 1e-3
        assert np.abs(out[0] - out[1]).max() <= 5e-3


def _start_icp(tr, seq):
    M0, th0 = tr.initial_pose(seq, None, 0)
    tr._upload_pose(M0, th0)
    tr.theta_prior.assign(tr.theta)
    tr.M_R_prior.assign(tr.M_R)
    tr.M_t_prior.assign(tr.M_t)


def _fit_both(seq_dir, check=None, **switch):
    """The ICP rounds of frame 1 (upper_torso, given masks, 12 iterations) with a switch of
    ``TrackerConfig`` off and on: [(iterations, theta, M_t)] of each; ``check(tracker, on)``
    sees each tracker before its fit."""
    (name, _), = switch.items()
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    masks = seq.masks(1)
    out = []
    for on in (False, True):
        cfg = TrackerConfig(iterations=12, sampling=False, **{name: on})
        tr = Tracker(model, seq.cameras, config=cfg, device="cpu")
        _start_icp(tr, seq)
        if check is not None:
            check(tr, on)
        n = tr._icp(masks, cfg.iterations)
        out.append((n, tr.theta.numpy()[0].copy(), tr.M_t.numpy()[0].copy()))
    return out


def test_contour_levels_made_on_the_device_fit_as_the_host_levels(seq_dir):
    """``levels_on_device`` (the default on CUDA) changes where the low-pass levels are made,
    not the fit: on the CPU device the kernels' points equal NumPy's, so the same ICP rounds
    give the same pose."""
    def check(tr, on):
        assert tr._levels_on_device() is on

    out = _fit_both(seq_dir, check, levels_on_device=True)
    assert out[0][0] == out[1][0]
    np.testing.assert_allclose(out[1][1], out[0][1], atol=1e-5)
    np.testing.assert_allclose(out[1][2], out[0][2], atol=1e-6)


def test_back_face_cull_renders_and_fits_as_both_sides(seq_dir):
    """``cull_back_faces`` (the default on the CPU device) skips back faces that cannot be
    seen: each of the ICP's renders covers the pixels that drawing both sides covers (a
    pixel's face may change where a front and a back face tie in depth, at the silhouette),
    and the fit ends where drawing both sides ends."""
    from mocap.render import FrontFaces, NodeBuffer

    changed = []

    def check(tr, on):
        assert isinstance(tr.raster_faces, FrontFaces) is on
        if not on:
            return
        both = NodeBuffer(tr.cameras, device="cpu")
        rasterize = tr.nb.rasterize

        def spy(vertices, faces):
            rasterize(vertices, faces)
            both.rasterize(vertices, tr.faces)
            a, b = tr.nb.face_id.numpy(), both.face_id.numpy()
            assert np.array_equal(a >= 0, b >= 0)
            changed.append(int(np.sum(a != b)))

        tr.nb.rasterize = spy

    out = _fit_both(seq_dir, check, cull_back_faces=True)
    assert len(changed) >= out[1][0] and max(changed) <= 5
    np.testing.assert_allclose(out[1][1], out[0][1], atol=0.01)
    np.testing.assert_allclose(out[1][2], out[0][2], atol=1e-3)


def test_icp_stop_rule_on_the_device_equals_the_host_rule(seq_dir, device):
    """The ICP's stop rule runs as a kernel, so that a CUDA graph can hold it as a loop: it
    stops after the iteration, and at the pose, that the documented rule asked on the host
    gives (every third iteration at the last cut-off and final floor, the update below
    ``tol``)."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    masks = seq.masks(1)
    n = 30
    cfg = TrackerConfig(iterations=n, tol=0.0, sampling=False, cuda_graph=False)
    tr = Tracker(model, seq.cameras, config=cfg, device=device)
    _start_icp(tr, seq)
    norms, thetas = [], []
    iteration = tr._iteration

    def spy(*args, **kwargs):
        iteration(*args, **kwargs)
        norms.append(float(tr.solver.step_norm.numpy()[0]))
        thetas.append(tr.theta.numpy()[0].copy())

    tr._iteration = spy
    assert tr._icp(masks, n) == n == len(norms)
    sched, floors = cfg.schedule(), cfg.floors()
    checks = [it for it in range(3, n + 1, 3) if sched[it - 1] == sched[-1] and floors[it - 1] <= floors[-1]]
    assert checks[0] < n and tr.schedule_graph().first_check(sched, floors) == 0  # tol 0: no rule
    # a tolerance just above the smallest update at a check before the last: the rule
    # stops there, and not before (every earlier check's update is larger)
    stop = min(checks[:-1], key=lambda it: (norms[it - 1], it))
    tol = float(np.nextafter(np.float64(norms[stop - 1]), np.inf))
    # CUDA's float32 atomics change the updates from run to run: there only the rule's
    # first check, which a huge tolerance always passes
    cases = ((tol, stop), (1.0e9, checks[0])) if device == "cpu" else ((1.0e9, checks[0]),)
    for t, expected in cases:
        tr2 = Tracker(model, seq.cameras, config=dataclasses.replace(cfg, tol=t), device=device)
        _start_icp(tr2, seq)
        assert tr2.schedule_graph().first_check(sched, floors) == checks[0]
        assert tr2._icp(masks, n) == expected
        if device == "cpu":
            np.testing.assert_array_equal(tr2.theta.numpy()[0], thetas[expected - 1])


def test_icp_stop_rule_inside_the_cuda_graph(seq_dir):
    """On CUDA the frame's graph holds the stop rule as a conditional loop: a tolerance no
    update misses ends it at the first check, as the eager launches do."""
    if not wp.is_cuda_available() or not wp.is_conditional_graph_supported():
        pytest.skip("conditional CUDA graph nodes need a CUDA 12.4+ device")
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    masks = seq.masks(1)
    counts, first = [], []
    for graph, tol in ((True, 1.0e9), (False, 1.0e9), (True, 0.0)):
        cfg = TrackerConfig(iterations=30, tol=tol, sampling=False, cuda_graph=graph)
        tr = Tracker(model, seq.cameras, config=cfg, device="cuda:0")
        _start_icp(tr, seq)
        counts.append(tr._icp(masks, cfg.iterations))
        first.append(tr.schedule_graph().first_check(cfg.schedule(), cfg.floors()))
        assert np.all(np.isfinite(tr.theta.numpy()))
    assert 0 < first[0] == first[1] < cfg.iterations and first[2] == 0  # tol 0: no rule
    assert counts == [first[0], first[0], cfg.iterations]


def test_camera_groups_on_host_threads_give_the_same_icp(seq_dir, monkeypatch):
    """On the CPU device the render and the pair search run in groups of cameras on host
    threads (and the normal equations' BLAS on one thread whatever their number): the same
    ICP, bit for bit."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    cfg = TrackerConfig(iterations=10, tol=0.0, sampling=False)
    masks = seq.masks(1)
    out = []
    for threads in ("1", "3"):
        monkeypatch.setenv("MOCAP_THREADS", threads)
        tr = Tracker(model, seq.cameras, config=cfg, device="cpu")
        assert len(tr.nb._groups) == min(int(threads), len(seq.cameras))
        M0, th0 = tr.initial_pose(seq, None, 0)
        tr._upload_pose(M0, th0)
        tr.theta_prior.assign(tr.theta)
        tr.M_R_prior.assign(tr.M_R)
        tr.M_t_prior.assign(tr.M_t)
        assert tr._icp(masks, cfg.iterations) == cfg.iterations
        out.append(np.concatenate([a.ravel() for a in tr._download_pose()]))
    assert np.array_equal(out[0], out[1])


@pytest.mark.parametrize("margin", [0.03, -0.12])
def test_partial_model_clipping_on_the_device_equals_numpy(seq_dir, device, margin):
    """upper_torso on a whole-body render: the legs' contour goes, the rest stays, and the
    kernels (faces_beyond_cut, clip_to_cut, compact_clipped) keep what the NumPy reference
    keeps (float32 rays: a point exactly at a threshold may differ). With the cut raised
    into the trunk (negative margin) the lower trunk counts as a modelled part beyond it,
    whose contour the ``cut_keep_px`` rule keeps."""
    from mocap.tracker import clip_contours_reference

    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    kept = []
    for keep_px in (4.0, 0.0):
        cfg = TrackerConfig(iterations=12, cut_keep_px=keep_px, cut_margin=margin)
        tr = Tracker(model, seq.cameras, config=cfg, device=device)
        M0, th0 = tr.initial_pose(seq, None, 1)
        tr._upload_pose(M0, th0)
        sched, levels, lv = tr._contour_levels(seq.masks(1), cfg.iterations)
        pts, cnt = (a[:, 0].copy() for a in lv.arrays())
        full = cnt.copy()
        ref_pts, ref_cnt = pts.copy(), cnt.copy()
        out = tr._pose_and_render()
        clip_contours_reference(tr.cameras, ref_pts, ref_cnt, tr._download_pose()[0], tr.cut, cfg,
                                out.vertices.numpy()[0], tr.nb.face_id.numpy(), np.asarray(model.faces))
        tr._clip_to_model(pts, cnt)
        assert np.all(ref_cnt < 0.9 * full), "the legs' contour should go"
        assert np.abs(cnt - ref_cnt).max() <= 2
        for li in range(len(levels)):
            for c in range(len(tr.cameras)):
                a, b = pts[li, c, :cnt[li, c]], ref_pts[li, c, :ref_cnt[li, c]]
                # the kept points are the same points (at most a threshold case apart)
                d = np.abs(a[:, None] - b[None]).max(axis=2).min(axis=1)
                assert np.sum(d > 1e-4) <= 2
        kept.append(cnt.sum())
    if margin < 0:
        assert kept[0] > kept[1] + 20


def test_interrupted_run_keeps_finished_frames(seq_dir, tmp_path):
    seq = mocap.open_sequence(seq_dir, use_masks=True)

    class Interrupted:
        """The sequence, but the run is interrupted (Ctrl-C) when frame 2 is read."""

        def __getattr__(self, name):
            return getattr(seq, name)

        def masks(self, k):
            if k == 2:
                raise KeyboardInterrupt
            return seq.masks(k)

    model = mocap.load_model("upper_torso")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=5, sampling=False), device="cpu")
    with pytest.raises(KeyboardInterrupt):
        tr.track(Interrupted(), out=tmp_path / "out")
    assert TrackResult.load(tmp_path / "out").frames.tolist() == [0, 1]


def test_results_carry_the_folder_frame_numbers_of_a_selection(seq_dir, tmp_path):
    # --frames 2:4: the results' frame column is 2, 3 (the recording's and the truth's
    # numbers), so eval, render and other tools line them up without an offset
    seq = mocap.open_sequence(seq_dir, frames=range(2, 4), use_masks=True)
    model = mocap.load_model("upper_torso")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=10, sampling=False), device="cpu")
    res = tr.track(seq, out=tmp_path / "out")
    assert res.frames.tolist() == [2, 3]
    assert TrackResult.load(tmp_path / "out").frames.tolist() == [2, 3]
    with open(tmp_path / "out" / "joints.csv") as fh:
        assert sorted({int(line.split(",")[0]) for line in list(fh)[1:]}) == [2, 3]
    e = mocap.evaluate(tmp_path / "out", seq_dir / "ground_truth")
    assert e["frames"] == 2 and e["overall_mm"]["mean"] < 25.0
    # the overlay finds the folder's frame in the selection (and says so when it is not there)
    from mocap.viz import overlay_images

    assert overlay_images(seq, res, model, 1).shape[0] == len(seq.cameras)
    with pytest.raises(mocap.SequenceError, match="not among the selected frames"):
        seq.selected_index(0)


def test_unreadable_frame_is_held_and_the_run_goes_on(seq_dir, tmp_path):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=5, sampling=False), device="cpu")
    with pytest.warns(UserWarning, match="frame 1"):
        res = tr.track(UnreadableMasks(seq, 1, "cannot read masks/cam_02/000001.png"), out=tmp_path / "out")
    assert res.diagnostics["failed"].tolist() == [False, True, False, False]
    assert res.summary()["frames_failed"] == [1]


def test_implausibly_fast_fit_is_refitted_then_held(seq_dir, tmp_path):
    """A fit that moves the body 0.5 m in one frame (15 m/s at 30 fps) is tried again from
    the previous pose; a retry that jumps as well is replaced by the previous pose, flagged
    as gated, and the run goes on. A retry that stays is taken."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=5, sampling=False, fit_build=False,
                                                          fit_scale=False), device="cpu")
    init = {k: v[0] for k, v in seq.ground_truth_joints.items()}  # inverse kinematics only
    real = tr.track_frame
    calls = []

    def jumpy(jumps):
        def track_frame(M, theta, **kw):
            M2, th2, info = real(M, theta, **kw)
            calls.append(len(calls))
            if len(calls) in jumps:
                M2 = M2.copy()
                M2[:3, 3] += [0.5, 0.0, 0.0]
                info["centres"] = None
            return M2, th2, info
        return track_frame

    tr.track_frame = jumpy({3, 4})  # frame 2 and its retry jump
    with pytest.warns(UserWarning, match="frame 2: .*implausibly fast"):
        res = tr.track(seq, init=init, out=tmp_path / "held")
    assert res.diagnostics["gated"].tolist() == [False, False, True, False]
    assert res.summary()["frames_gated"] == [2]
    np.testing.assert_array_equal(res.M[2], res.M[1])
    np.testing.assert_array_equal(res.theta[2], res.theta[1])
    assert np.abs(res.M[3][:3, 3] - res.M[1][:3, 3]).max() < 0.1  # tracking went on
    assert TrackResult.load(tmp_path / "held").diagnostics["gated"].tolist() == [False, False, True, False]

    calls.clear()
    tr.track_frame = jumpy({3})  # only the first try of frame 2 jumps: the retry is kept
    res = tr.track(seq, init=init)
    assert not res.diagnostics["gated"].any() and len(calls) == 5
    assert np.abs(res.M[2][:3, 3] - res.M[1][:3, 3]).max() < 0.1
    # off: the jump is kept
    calls.clear()
    tr.config = dataclasses.replace(tr.config, max_joint_speed=0.0, max_body_speed=0.0)
    res = tr.track(seq, init=init)
    assert len(calls) == 4 and np.abs(res.M[2][0, 3] - res.M[1][0, 3]) > 0.4


def test_hypotheses_scored_in_one_batch_rank_the_true_pose_first(seq_dir):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("full_body")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(n_hypotheses=6), device="cpu")
    gt = np.load(seq_dir / "ground_truth" / "pose.npz")
    # the sequence is rendered from the full-resolution model: its pose fits the paper mesh
    M, theta = gt["M"][0], gt["theta"][0]
    Ms = np.stack([M] + [M @ np.diag([1.0, 1.0, 1.0, 1.0]) for _ in range(5)])
    ths = np.stack([theta] + [theta + np.radians(20.0) * np.eye(model.n_joints)[k * 5] for k in range(5)])
    for k in range(1, 6):
        Ms[k][:3, 3] += [0.02 * k, -0.01 * k, 0.0]
    scores = tr.score_hypotheses(seq.masks(0), Ms, ths)
    assert scores.shape == (6,) and int(np.argmax(scores)) == 0
    assert scores[0] > 0.9


def test_automatic_start_warns_when_the_scale_is_at_the_search_bound(seq_dir, monkeypatch):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    tr = Tracker(mocap.load_model("full_body"), seq.cameras, config=TrackerConfig(iterations=2), device="cpu")
    monkeypatch.setattr(Tracker, "_silhouette_scale", lambda self, *a, **k: float(Tracker.SCALE_SEARCH[0]))
    with pytest.warns(UserWarning, match="bound of the search"):
        tr.auto_initial_pose(seq, n_headings=4)


def test_automatic_start_finds_the_subject_and_its_heading(seq_dir):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("full_body")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=20), device="cpu")
    M, theta = tr.auto_initial_pose(seq)
    c = pose(model, M, theta).centres
    gt = seq.ground_truth_joints
    err = np.array([np.linalg.norm(c[j] - gt[n][0]) for j, n in enumerate(model.centre_names)]) * 1000
    # front and back told apart: a left/right swap would put the shoulders 300 mm off
    assert err.mean() < 30.0, err.round(0)


def test_automatic_start_honours_the_facing_camera(seq_dir):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("full_body")
    gt = np.load(seq_dir / "ground_truth" / "pose.npz")
    fwd = gt["M"][0][:3, :3] @ [0.0, -1.0, 0.0]  # the model faces -Y at rest
    pelvis = seq.ground_truth_joints["pelvis"][0]
    dots = [fwd[:2] @ (c.center - pelvis)[:2] / np.linalg.norm((c.center - pelvis)[:2]) for c in seq.cameras]
    front, back = seq.cameras[int(np.argmax(dots))].name, seq.cameras[int(np.argmin(dots))].name
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=20), device="cpu")
    errs = {}
    for name in (front, back):
        M, theta = tr.auto_initial_pose(seq, facing=name)
        c = pose(model, M, theta).centres
        errs[name] = np.mean([np.linalg.norm(c[j] - seq.ground_truth_joints[n][0]) for j, n in enumerate(model.centre_names)])
    assert errs[front] < 0.03 < errs[back], errs  # the wrong hint gives the mirrored fit
    with pytest.raises(TrackerError, match="cameras"):
        tr.auto_initial_pose(seq, facing="cam_99")


def test_automatic_start_searches_the_arms(seq_dir, tmp_path):
    """A hand at the face (the first frame of CMU 01_01): the fit from arms lowered holds
    that arm out along two cameras' line of sight, where the outlier rule drops its pairs;
    the search over each arm's shoulder and elbow reaches it (with the combined refits, or
    with the arm presets alone and the merge of each arm's best settings)."""
    model = mocap.load_model("full_body", resolution="paper")
    gt = np.load(seq_dir / "ground_truth" / "pose.npz")
    theta = gt["theta"][:1].copy()
    for n, deg in (("l_clav_elev", 16), ("l_shoulder_flex", 46), ("l_shoulder_abd", -9),
                   ("l_shoulder_rot", 11), ("l_elbow_flex", 91)):
        theta[0, model.joint_names.index(n)] = np.radians(deg)
    mocap.synthesize(tmp_path, motion=(gt["M"][:1], theta), model=model, size=(328, 245), seed=3)
    seq = mocap.open_sequence(tmp_path, use_masks=True)
    wrist = model.centre_names.index("l_wrist")
    errs = {}
    for refits in (None, 0, Tracker.ARM_REFITS):  # None: no search; 0: the presets and the merge
        tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=20), device="cpu")
        if refits is None:
            tr._search_arms = lambda masks, best, images=None: best
        else:
            tr.ARM_REFITS = refits
        M, th = tr.auto_initial_pose(seq)
        errs[refits] = 1000 * np.linalg.norm(pose(tr.model, M, th).centres[wrist] - seq.ground_truth_joints["l_wrist"][0])
    assert errs[None] > 100.0, errs  # the case is hard without the search
    assert errs[0] < 30.0 and errs[Tracker.ARM_REFITS] < 30.0, errs


def test_arms_of_a_slim_subject_are_searched_again_in_its_build(tmp_path):
    """A slim subject (x0.9, girth x0.85, limbs x1.06) with the arms hanging by the trunk
    (CMU 14_14, first frame): the automatic start, in the template's build, hides the right
    arm behind the trunk's silhouette in two cameras, and the build fit leaves it there;
    the arms' second search in the fitted build finds it (measured: wrist 49 -> 4 mm)."""
    from mocap.model.ik import reshape_model, scale_model

    body = mocap.load_model("full_body", resolution="paper")
    limbs = {s: 1.06 for s in body.segment_names if s.split("_", 1)[-1] in ("upperarm", "forearm", "thigh", "shank")}
    slim = scale_model(reshape_model(body, lengths=limbs, girth=0.85), 0.9)
    mocap.synthesize(tmp_path / "s", bvh=BVH, model=slim, frames=1, size=(328, 245), resolution="paper", seed=3)
    seq = mocap.open_sequence(tmp_path / "s", use_masks=True)
    model = mocap.load_model("full_body")
    errs = {}
    for again in (False, True):
        tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=15), device="cpu")
        if not again:
            tr._search_arms_in_build = lambda M, th: (M, th)
        res = tr.track(seq, init=tr.auto_initial_pose(seq))  # as the CLI does: the start's pose passed on
        assert res.build, "the slim build should be fitted"
        e = _errors_mm(res, seq)[0]
        errs[again] = max(e[res.centre_names.index(n)] for n in ("l_wrist", "r_wrist"))
    assert errs[False] > 25.0, errs  # the case is hard without the second search
    assert errs[True] < 12.0, errs


def test_automatic_start_reaches_a_crouch(seq_dir, tmp_path):
    """A first frame crouching, the trunk forward (the dip before a jump): the first-frame
    fit from standing does not reach it (and the scale search, standing, makes the subject
    small); a start posture bent at the hips and knees does. The crouch is none of the
    start postures (it lies between the last two).

    The crouch was (0.5, 0.3, 0.75, 0.5) until the low-pass kept its cut-off harmonic itself
    (2026-12-21, ``lowpass._frequencies``): with that fix the fit from standing reached it
    (1.3 mm), so the test crouches deeper, where standing still fails (165 mm)."""
    from mocap import geometry

    model = mocap.load_model("full_body", resolution="paper")
    names = list(model.joint_names)
    gt = np.load(seq_dir / "ground_truth" / "pose.npz")
    theta = gt["theta"][0].copy()
    pitch, spine, thigh, shank = 0.55, 0.35, 0.85, 0.55
    theta[names.index("spine_flex")] = spine
    for side in ("l_", "r_"):
        theta[names.index(side + "hip_flex")] = pitch + thigh
        theta[names.index(side + "knee_flex")] = thigh + shank
        theta[names.index(side + "ankle_dorsi")] = shank
    M = gt["M"][0].copy()
    M[:3, :3] = M[:3, :3] @ geometry.exp_so3([pitch, 0.0, 0.0])
    V = pose(model, M, theta).vertices
    M[2, 3] += float(np.asarray(model.rest_vertices)[:, 2].min() - V[:, 2].min())  # feet on the floor
    mocap.synthesize(tmp_path, motion=(M[None], theta[None]), model=model, size=(328, 245), seed=5)
    seq = mocap.open_sequence(tmp_path, use_masks=True)
    errs = {}
    for postures in ((), Tracker.START_POSTURES):
        tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=20), device="cpu")
        tr.START_POSTURES = postures
        if postures:
            Mf, th = tr.auto_initial_pose(seq, n_headings=8)
        else:  # standing, the scale search fails at its bound
            with pytest.warns(UserWarning, match="bound of the search"):
                Mf, th = tr.auto_initial_pose(seq, n_headings=8)
        c = pose(tr.model, Mf, th).centres
        errs[len(postures)] = 1000 * np.mean([np.linalg.norm(c[j] - seq.ground_truth_joints[n][0])
                                              for j, n in enumerate(model.centre_names)])
    # from standing: 13 mm, the hips off (35 mm, an arm folded onto the trunk too, before the
    # outlier floor fell over the schedule); from the postures 1 mm
    assert errs[len(Tracker.START_POSTURES)] < 10.0, errs
    assert errs[0] > 4.0 * errs[len(Tracker.START_POSTURES)], errs


def test_empty_scene_foreground_grows_into_camouflage(rng):
    """A person whose legs differ from the empty scene by 22 grey levels only (dark trousers
    over a dark floor), the rest by 60, the scene's noise sigma 4: the fixed threshold of 30
    drops the legs, the growth from the strong pixels keeps them, and a patch of the scene
    that differs as weakly but touches no strong pixel stays out."""
    import types

    from mocap.tracker import median_foreground

    H, W = 120, 100
    bg = rng.uniform(40, 200, (1, H, W, 3))
    truth = np.zeros((1, H, W), bool)
    img = bg.copy()
    img[0, 10:60, 40:60] += 60.0  # trunk
    img[0, 60:110, 42:58] += 22.0  # legs
    truth[0, 10:110, 40:60] = True
    truth[0, 60:110, 58:60] = truth[0, 60:110, 40:42] = False
    img[0, 20:40, 5:20] += 22.0  # a weakly different patch of the scene, away from the person
    img = np.clip(img + rng.normal(0, 4.0, img.shape), 0, 255).astype(np.uint8)
    seq = types.SimpleNamespace(frame=lambda f: img)
    iou = {}
    for grow in (False, True):
        m = median_foreground(seq, 0, background=bg, kernel=3, close_iterations=2, grow=grow)[0] > 0
        iou[grow] = (m & truth[0]).sum() / (m | truth[0]).sum()
        assert not m[20:40, 5:20].any()
    assert iou[False] < 0.6 and iou[True] > 0.95, iou


def test_start_on_median_silhouettes_is_refused_when_nothing_fits_them(seq_dir):
    """The check after a start on median-difference silhouettes: the model's own
    silhouettes pass; fragments beside it (what is left when the median holds the subject)
    are refused with an error that says what to do."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("full_body", resolution="paper")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=10), device="cpu")
    gt = np.load(seq_dir / "ground_truth" / "pose.npz")
    start = (1.0, gt["M"][0], gt["theta"][0])
    own = np.stack([(m > 0).astype(np.uint8) * 255 for m in seq.masks(0)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tr._check_median_start(own, start, 0)
    fragments = np.zeros_like(own)
    fragments[:, :30, :30] = 255  # a corner of each image: no part of the subject
    with pytest.raises(TrackerError, match="frame 7.*median holds them.*background/.*--init-joints"):
        tr._check_median_start(fragments, start, 7)


def test_automatic_start_uses_images_of_the_empty_scene(seq_dir, tmp_path):
    """Images only, a subject who stays in place: the median over the frames holds the
    subject and its difference mask is no silhouette (the start finds none); with images
    of the empty scene (background/) the start's silhouettes come from them, the candidates
    are fitted to them as to given masks, and the model is placed on the subject (pelvis
    17 mm, mean 31 mm at this size against 1-2 mm from the true masks)."""
    import shutil

    model = mocap.load_model("full_body", resolution="paper")
    gt = np.load(seq_dir / "ground_truth" / "pose.npz")
    T = 5
    mocap.synthesize(tmp_path / "s", motion=(np.repeat(gt["M"][:1], T, axis=0), np.repeat(gt["theta"][:1], T, axis=0)),
                     model=model, size=(328, 245), background="noise", noise=4.0, empty_frames=2, seed=7)
    fwd = gt["M"][0][:3, :3] @ [0.0, -1.0, 0.0]  # the model faces -Y at rest
    pelvis = mocap.open_sequence(seq_dir).ground_truth_joints["pelvis"][0]
    k = model.centre_names.index("pelvis")
    errs = {}
    for empty in (True, False):
        if not empty:
            shutil.rmtree(tmp_path / "s" / "background")
        seq = mocap.open_sequence(tmp_path / "s")
        dots = [fwd[:2] @ (c.center - pelvis)[:2] / np.linalg.norm((c.center - pelvis)[:2]) for c in seq.cameras]
        front = seq.cameras[int(np.argmax(dots))].name  # images alone barely tell front from back
        tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=20), device="cpu")
        tr.ARM_REFITS = 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                M, th = tr.auto_initial_pose(seq, n_headings=8, facing=front)
            except TrackerError as exc:  # fewer than two cameras with a silhouette
                assert not empty and "median over the recording" in str(exc)
                errs[empty] = np.inf
                continue
        errs[empty] = 1000 * np.linalg.norm(pose(tr.model, M, th).centres[k] - pelvis)
    assert errs[True] < 50.0, errs  # 17 mm
    assert errs[False] > 100.0, errs


def test_automatic_start_faces_the_way_the_subject_walks(seq_dir, tmp_path):
    """The same first frame, then moving 1 m/s forwards or backwards: the travel cue keeps
    the candidate headings that face where the subject goes (so a backwards walker is
    turned round: the cue, not the first frame's silhouettes, decides), and a subject
    standing still gives no cue."""
    model = mocap.load_model("full_body", resolution="paper")
    gt = np.load(seq_dir / "ground_truth" / "pose.npz")
    M0, th0 = gt["M"][0], gt["theta"][0]
    fwd = M0[:3, :3] @ [0.0, -1.0, 0.0]  # the model faces -Y at rest
    fwd[2] = 0.0
    fwd /= np.linalg.norm(fwd)
    T = 16
    facing = {}
    for speed in (1.0, -1.0, 0.0):
        Ms = np.repeat(M0[None], T, axis=0)
        Ms[:, :3, 3] += speed * np.arange(T)[:, None] / 30.0 * fwd
        d = tmp_path / f"v{speed}"
        mocap.synthesize(d, motion=(Ms, np.repeat(th0[None], T, axis=0)), model=model, size=(328, 245),
                         fps=30.0, seed=3)
        seq = mocap.open_sequence(d, use_masks=True)
        tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=10), device="cpu")
        masks = np.stack([cv2.resize(m, tr.size, interpolation=cv2.INTER_NEAREST) for m in seq.masks(0)])
        centre = tr._centroid_point(masks)
        travel = tr._travel_direction(seq, 0, centre, lambda f: np.stack(
            [cv2.resize(m, tr.size, interpolation=cv2.INTER_NEAREST) for m in seq.masks(f)]))
        if speed == 0.0:
            assert travel is None
            continue
        assert travel @ (np.sign(speed) * fwd[:2]) > 0.95, travel
        M, _ = tr.auto_initial_pose(seq)
        facing[speed] = float((M[:3, :3] @ [0.0, -1.0, 0.0])[:2] @ fwd[:2])
    assert facing[1.0] > 0.8 and facing[-1.0] < -0.8, facing


def test_limbs_split_the_model_at_its_branchings(seq_dir):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    for name in ("upper_torso", "full_body"):
        model = mocap.load_model(name)
        tr = Tracker(model, seq.cameras, device="cpu")
        limbs = [[model.joint_names[j] for j in limb] for limb in tr._limbs()[0]]
        assert sorted(j for limb in limbs for j in limb) == sorted(model.joint_names)
        arms = [limb for limb in limbs if limb[0].endswith("clav_elev")]
        assert [len(a) for a in arms] == [7, 7] and all(a[-1].endswith("forearm_sup") for a in arms)
        assert ["neck_flex", "neck_lat", "neck_rot"] in limbs


def test_sampling_step_recovers_a_lost_arm(seq_dir):
    """Frame 1 predicted with the left arm swung 60 deg away (a velocity overshoot): ICP
    alone folds the arm into a wrong fit; the sampling step's limb hypotheses (the arm at
    the previous frame's angles, at rest, mirrored, then a pattern search) find it."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("full_body")
    gt = np.load(seq_dir / "ground_truth" / "pose.npz")
    M, theta = gt["M"][1], gt["theta"][1].copy()
    lim = model.joint_limits
    for n, d in (("l_shoulder_abd", 60.0), ("l_shoulder_flex", 40.0)):
        j = model.joint_names.index(n)
        theta[j] = np.clip(theta[j] + np.radians(d), lim[j, 0], lim[j, 1])
    wrist = model.centre_names.index("l_wrist")
    truth = seq.ground_truth_joints["l_wrist"][1]
    errs = {}
    for sampling in (False, True):
        cfg = TrackerConfig(sampling=sampling, sampling_iou=0.95, iterations=20)
        tr = Tracker(model, seq.cameras, config=cfg, device="cpu")
        tr.track_frame(gt["M"][0], gt["theta"][0], masks=seq.masks(0))
        Mf, thf, info = tr.track_frame(M, theta, masks=seq.masks(1))
        errs[sampling] = 1000 * np.linalg.norm(pose(model, Mf, thf).centres[wrist] - truth)
    assert errs[False] > 50.0, errs  # the case is hard for the ICP alone
    assert errs[True] < 15.0, errs


def test_subject_of_another_build_is_tracked_at_its_scale(tmp_path):
    """A subject 10 % smaller than the template: the start from joint centres fits the body
    scale, and the scaled model keeps the joint centres that the template misses."""
    from mocap.model.ik import scale_model

    small = scale_model(mocap.load_model("full_body", resolution="paper"), 0.9)
    mocap.synthesize(tmp_path / "s", bvh=BVH, model=small, frames=2, size=(328, 245), resolution="paper", seed=4)
    seq = mocap.open_sequence(tmp_path / "s", use_masks=True)
    model = mocap.load_model("full_body")
    errs = {}
    for fit in (True, False):
        # the uniform scale alone (the build fit would make up some of the template's error)
        tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=15, fit_scale=fit, fit_build=False),
                     device="cpu")
        res = tr.track(seq, out=tmp_path / f"out{fit}")
        errs[fit] = _errors_mm(res, seq).mean()
        if fit:
            assert res.body_scale == pytest.approx(0.9, abs=0.01)
            assert TrackResult.load(tmp_path / "outTrue").body_scale == pytest.approx(res.body_scale)
            assert tr.template is model and tr.model is not model
            # a later sequence of a template-sized subject goes back to the template
            tr.initial_pose(mocap.open_sequence(seq_dir_template(tmp_path), use_masks=True), None, 0)
            assert tr.model is model and tr.body_scale == 1.0
    assert errs[True] < 12.0
    assert errs[False] > 2 * errs[True]
    # without joint centres the automatic start finds the scale from the silhouettes
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=15), device="cpu")
    tr.auto_initial_pose(seq)
    assert tr.body_scale == pytest.approx(0.9, abs=0.03)


def test_subject_of_a_heavier_build_is_fitted(tmp_path):
    """A subject 15 % wider than the template about every bone: the first frame's silhouettes
    give its girth (lengths stay), and the reshaped model keeps the joint centres that the
    template's build misses; the build is saved and a template-built subject keeps the template."""
    import json

    from mocap.model.ik import reshape_model

    heavy = reshape_model(mocap.load_model("full_body", resolution="paper"), girth=1.15)
    mocap.synthesize(tmp_path / "h", bvh=BVH, model=heavy, frames=2, size=(328, 245), resolution="paper", seed=4)
    seq = mocap.open_sequence(tmp_path / "h", use_masks=True)
    model = mocap.load_model("full_body")
    errs = {}
    for fit in (True, False):
        tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=15, fit_build=fit), device="cpu")
        res = tr.track(seq, out=tmp_path / f"o{fit}")
        errs[fit] = _errors_mm(res, seq).mean()
        if fit:
            for sg in ("torso", "l_upperarm", "r_thigh"):
                assert res.build["girth"][sg] == pytest.approx(1.15, abs=0.07), res.build
            for sg in ("torso", "l_forearm", "l_shank"):
                assert res.build["length"][sg] == pytest.approx(1.0, abs=0.04), res.build
            assert json.loads((tmp_path / "oTrue" / "summary.json").read_text())["build"] == res.build
            back = TrackResult.load(tmp_path / "oTrue")
            assert back.build == res.build
            # the loaded result rebuilds the model that was tracked (overlays, exports)
            sub = back.subject_model()
            assert np.abs(sub.rest_vertices - res.model.rest_vertices).max() < 1e-5
            assert np.abs(pose(sub, back.M[0], back.theta[0]).centres - back.centres[0]).max() < 1e-4
            # the next sequence starts from the template again, and its template-built
            # subject keeps it (or nearly)
            res_t = tr.track(mocap.open_sequence(seq_dir_template(tmp_path), use_masks=True))
            assert all(abs(f - 1.0) < 0.035 for kind in res_t.build.values() for f in kind.values()), res_t.build
        else:
            assert res.build == {}
    assert errs[True] < 0.75 * errs[False], errs  # measured 10.9 against 17.7 mm
    # silhouettes taken as segmented need a clear gain per step (build_min_gain): a trunk
    # 15 % heavier gains far more than that
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=15), device="cpu")
    M, th = tr.initial_pose(seq, None, 0)
    tr.fit_build(seq.masks(0), M, th, segmented=True)
    assert tr.build["girth"]["torso"] == pytest.approx(1.15, abs=0.07), tr.build


def test_switching_to_a_reshaped_model_keeps_the_pose_and_its_priors(seq_dir):
    """The build fit switches the model (set_model) and re-fits the pose for every trial
    build: an ICP after the switch must run as it would without it. Until 2026-12-20 the
    switch zeroed the temporal and root priors, every refit was pulled towards the world
    origin, and a ``lower_body`` start 8.6 mm off became 205 mm."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("lower_body")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=15, sampling=False), device="cpu")
    M, th = tr.initial_pose(seq, None, 0)
    M0, th0, _ = tr.track_frame(M, th, masks=seq.masks(0))
    masks = tr._frame_masks(seq.masks(0))
    runs = []
    for switch in (False, True):
        tr._upload_pose(M0, th0)
        if switch:
            tr.set_model(tr.model, tr.body_scale)
        tr._icp(masks, 10)
        runs.append(tr._download_pose())
    np.testing.assert_allclose(runs[1][0], runs[0][0], atol=1e-6)
    np.testing.assert_allclose(runs[1][1], runs[0][1], atol=1e-6)


def test_limb_lengths_start_from_joint_centres(tmp_path):
    """Started from joint centres, the arms' and legs' lengths come from their bones (the
    silhouettes' search goes on from there); without the build fit they stay the template's."""
    from mocap.model.ik import reshape_model

    limbs = {"l_upperarm": 1.08, "r_upperarm": 1.08, "l_forearm": 1.08, "r_forearm": 1.08,
             "l_thigh": 0.94, "r_thigh": 0.94, "l_shank": 0.94, "r_shank": 0.94}
    body = reshape_model(mocap.load_model("full_body", resolution="paper"), lengths=limbs)
    mocap.synthesize(tmp_path / "l", bvh=BVH, model=body, frames=1, size=(328, 245), resolution="paper", seed=4)
    seq = mocap.open_sequence(tmp_path / "l", use_masks=True)
    model = mocap.load_model("full_body")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=10), device="cpu")
    M, th = tr.initial_pose(seq, None, 0)
    # relative to the uniform scale fitted first
    s = tr.body_scale
    assert tr.build["length"]["l_forearm"] * s == pytest.approx(1.08, abs=0.01), (s, tr.build)
    assert tr.build["length"]["r_shank"] * s == pytest.approx(0.94, abs=0.01), (s, tr.build)
    centres = pose(tr.model, M, th).centres
    wrist = tr.model.centre_names.index("l_wrist")
    assert 1000 * np.linalg.norm(centres[wrist] - seq.ground_truth_joints["l_wrist"][0]) < 10.0
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=10, fit_build=False), device="cpu")
    tr.initial_pose(seq, None, 0)
    assert tr.build == {}


def seq_dir_template(tmp_path):
    out = tmp_path / "t"
    if not (out / "meta.json").is_file():
        mocap.synthesize(out, bvh=BVH, frames=1, size=(328, 245), resolution="paper", seed=4)
    return out


def test_background_model_from_empty_frames_and_tracked_frames(tmp_path):
    out = tmp_path / "bg"
    mocap.synthesize(out, bvh=BVH, frames=2, size=(328, 245), resolution="paper", seed=5,
                     background="noise", noise=4.0, empty_frames=3)
    seq = mocap.open_sequence(out, use_masks=True)
    tr = Tracker(mocap.load_model("full_body", resolution="paper"), seq.cameras,
                 config=TrackerConfig(iterations=8, segmentation_rounds=1, sampling=False, background_learn=True),
                 device="cpu")
    bgm = tr.background_model(seq.background_images())
    assert bgm.shape == (4, 245, 328) and bgm.learnt.all() and np.all(bgm.count.numpy() == 3)
    # tracking from the images picks up background/ itself and learns on from each frame,
    # away from the person only
    res = tr.track(seq, use_masks=False)
    assert len(res.frames) == 2 and not np.any(res.diagnostics["failed"])
    count = tr.background.count.numpy()
    person = (seq.masks(0) > 0) | (seq.masks(1) > 0)
    assert np.all(count[person] == 3)
    far = np.stack([cv2.dilate(p.astype(np.uint8), np.ones((61, 61), np.uint8)) == 0 for p in person])
    assert np.all(count[far] == 5)
    assert np.all(np.abs(tr.background.sigma - 4.0) < 1.5), tr.background.sigma


def _segmented_case(out, seed, empty_frames):
    """A two-frame synthetic sequence for segmentation (noise background, images of the empty
    scene), its ground-truth poses and the full_body model."""
    mocap.synthesize(out, bvh=BVH, frames=2, size=(328, 245), resolution="paper", seed=seed,
                     background="noise", noise=4.0, empty_frames=empty_frames)
    seq = mocap.open_sequence(out, use_masks=False)
    return seq, np.load(out / "ground_truth" / "pose.npz"), mocap.load_model("full_body", resolution="paper")


def _count_calls(monkeypatch, obj, names) -> dict:
    """Wrap each method ``names`` of ``obj`` to count its calls: {name: calls so far}."""
    calls = dict.fromkeys(names, 0)
    for name in names:
        def counted(*args, _f=getattr(obj, name), _name=name, **kwargs):
            calls[_name] += 1
            return _f(*args, **kwargs)

        monkeypatch.setattr(obj, name, counted)
    return calls


def test_rounds_of_a_frame_make_the_background_results_once(tmp_path, monkeypatch):
    """The alternation's rounds (Fig. 24) segment one frame's images against one background
    model: its foreground test and level-set terms are made once a frame, with the pose of
    making them every round, bit for bit."""
    seq, gt, model = _segmented_case(tmp_path / "bg", seed=5, empty_frames=3)
    # segmentation_tol 0: every round runs
    cfg = TrackerConfig(iterations=8, segmentation_rounds=3, segmentation_tol=0.0, sampling=False)
    runs = []
    for cached in (True, False):
        tr = Tracker(model, seq.cameras, config=cfg, device="cpu")
        bgm = tr.background = tr.background_model(seq.background_images())
        calls = _count_calls(monkeypatch, bgm, ("terms", "foreground"))
        if not cached:
            monkeypatch.setattr(tr, "_per_frame", lambda what, stamp, make: make())
        M, theta, info = tr.track_frame(gt["M"][1], gt["theta"][1], images=seq.frame(1))
        runs.append((M, theta, calls))
    assert runs[0][2] == {"terms": 1, "foreground": 1} and runs[1][2] == {"terms": 3, "foreground": 3}
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_frame_takes_the_render_already_made_at_its_pose(tmp_path, monkeypatch):
    """A segmented frame's agreements and its eager ICP start take the render made at the
    same pose (by the segmentation or the agreement before them) instead of rendering it
    again: three renders fewer, and the same pose, agreements and silhouettes bit for bit."""
    seq, gt, model = _segmented_case(tmp_path / "reuse", seed=6, empty_frames=2)
    # a loose tolerance: the alternation stops after its first re-segmentation, so the final
    # agreement follows a segmentation at the same pose
    cfg = TrackerConfig(iterations=8, segmentation_rounds=3, segmentation_tol=1.0, sampling=False)
    runs = []
    for reuse in (True, False):
        tr = Tracker(model, seq.cameras, config=cfg, device="cpu")
        tr.background = tr.background_model(seq.background_images())
        if not reuse:
            iou, icp = tr._silhouette_iou, tr._icp
            monkeypatch.setattr(tr, "_silhouette_iou", lambda masks, upload=True, render=True: iou(masks, upload))
            monkeypatch.setattr(tr, "_icp", lambda *a, rendered=False, **k: icp(*a, **k))
        renders = _count_calls(monkeypatch, tr.nb, ("rasterize",))
        M, theta, info = tr.track_frame(gt["M"][1], gt["theta"][1], images=seq.frame(1))
        runs.append((M, theta, info, renders["rasterize"]))
    (M1, th1, i1, n1), (M2, th2, i2, n2) = runs
    assert n1 == n2 - 3, (n1, n2)
    np.testing.assert_array_equal(M1, M2)
    np.testing.assert_array_equal(th1, th2)
    for key in ("iou", "prediction_iou", "silhouettes"):
        np.testing.assert_array_equal(i1[key], i2[key])


def test_background_from_frames_learns_where_the_subject_walks_through(seq_dir, tmp_path):
    """No images of the empty scene: a subject walking 1 m/s across the rig. The background
    sampled from the sequence's own frames is learnt where they pass (and equals the empty
    scene there), not where they stand at the start."""
    model = mocap.load_model("full_body", resolution="paper")
    gt = np.load(seq_dir / "ground_truth" / "pose.npz")
    M0, th0 = gt["M"][0], gt["theta"][0]
    T = 24
    Ms = np.repeat(M0[None], T, axis=0)
    Ms[:, 0, 3] += np.linspace(-0.6, 0.6, T)
    mocap.synthesize(tmp_path, motion=(Ms, np.repeat(th0[None], T, axis=0)), model=model, size=(328, 245),
                     background="noise", noise=4.0, empty_frames=1, seed=5)
    seq = mocap.open_sequence(tmp_path, use_masks=False)
    empty = seq.background_images()[0].astype(float)
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=8), device="cpu")
    bgm = tr.background_from_frames(seq, Ms[0], th0)
    learnt = bgm.learnt
    person = [mocap.open_sequence(tmp_path, use_masks=True).masks(f) > 0 for f in (0, T // 2)]
    assert not learnt[person[0]].any()  # where the subject starts: never learnt
    # where they pass later, away from the start (by the margin): learnt from the other frames
    k = np.ones((2 * 15 + 3,) * 2, np.uint8)
    later = person[1] & ~np.stack([cv2.dilate(m.astype(np.uint8), k) > 0 for m in person[0]])
    # (a camera that the subject walks towards sees them over the same pixels throughout)
    share = [learnt[c][later[c]].mean() for c in range(len(later)) if later[c].sum() > 500]
    assert len(share) >= 2 and max(share) > 0.95, share
    err = np.abs(bgm.mean.numpy() - empty).max(axis=-1)
    assert np.median(err[learnt]) < 6.0 and np.percentile(err[later & learnt], 95) < 20.0


def test_tracker_segmenters_take_the_tracker_histogram_margin(seq_dir):
    """Both level-set rounds of the tracker use ``segment_hist_margin`` (the segmenter's own
    default guards a far looser start); a given ``segment`` config is used as it is."""
    from mocap.segment import SegmentConfig

    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso", resolution="paper")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(segment_hist_margin=1.5), device="cpu")
    first, refine = tr.segmenters()
    assert first.config.hist_margin == refine.config.hist_margin == 1.5
    assert refine.config.shape_lambda == tr.config.segment_refine_lambda
    own = SegmentConfig(iterations=12)
    tr = Tracker(model, seq.cameras, config=TrackerConfig(segment=own), device="cpu")
    assert tr.segmenters()[0].config == own and own.hist_margin == SegmentConfig().hist_margin


def test_pattern_search_climbs_to_the_best_pose_within_its_last_step():
    """The arm search's refinement on a known score: each pose moves to the peak of a smooth
    score over the searched joints (to within the last step), the others stay, and a pose
    already at the peak keeps its score."""
    peak = np.array([0.4, -0.7, 1.1, 0.2])
    dofs = [1, 2, 4, 5]
    lo, hi = np.full(7, -2.0), np.full(7, 2.0)

    def scored(thetas):
        thetas = np.clip(np.asarray(thetas, np.float64), lo, hi)
        return thetas, -np.sum((thetas[:, dofs] - peak) ** 2, axis=1)

    starts = np.zeros((3, 7))
    starts[0, dofs] = peak + [0.5, -0.4, 0.3, -0.6]
    starts[1, dofs] = peak - [0.2, 0.2, 0.2, 0.2]
    starts[2, dofs] = peak
    starts[:, [0, 3, 6]] = 0.7
    _, sc0 = scored(starts)
    thetas, sc = Tracker._pattern_search(scored, starts, sc0, dofs, rounds=8)
    assert np.all(sc >= sc0)
    assert np.abs(thetas[:, dofs] - peak).max() <= Tracker.ARM_STEPS[-1] + 1e-9
    assert np.all(thetas[:, [0, 3, 6]] == 0.7)
    assert sc[2] == pytest.approx(0.0)


def test_limb_lengths_from_joints_of_the_template_with_its_arms_down(seq_dir):
    """The template's own joint centres with the arms lowered (the shoulder's joint point
    migrates with the arm, 4.21, so their shoulder-elbow distance is shorter than at rest)
    start no build: the lengths are compared in the fitted pose. A subject with 8 % longer
    arms starts at about x1.08."""
    from mocap.model.ik import reshape_model

    model = mocap.load_model("upper_torso", resolution="paper")
    names = list(model.joint_names)
    theta = np.zeros(model.n_joints)
    for side in ("l_", "r_"):
        theta[names.index(side + "shoulder_abd")] = 1.2  # arms lowered towards the trunk
        theta[names.index(side + "elbow_flex")] = 0.3
    M = np.eye(4)
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    rest = dict(zip(model.centre_names, np.asarray(model.centre_rest, np.float64)))
    down = dict(zip(model.centre_names, pose(model, M, theta).centres))
    ratio = (np.linalg.norm(down["l_shoulder"] - down["l_elbow"])
             / np.linalg.norm(rest["l_shoulder"] - rest["l_elbow"]))
    assert ratio < 0.97, ratio  # the migration the comparison must not read as a shorter arm
    tr = Tracker(model, seq.cameras, device="cpu")
    tr._limb_lengths_from_joints(down)
    assert tr.build == {}
    arms = ("l_upperarm", "r_upperarm", "l_forearm", "r_forearm")
    longer = reshape_model(model, lengths={s: 1.08 for s in arms})
    tr = Tracker(model, seq.cameras, device="cpu")
    tr._limb_lengths_from_joints(dict(zip(longer.centre_names, pose(longer, M, theta).centres)))
    assert tr.build["length"]["l_upperarm"] == pytest.approx(1.08, abs=0.015)


def test_pair_search_starts_from_empty_keys_and_histogram(seq_dir):
    """The pair search's buffers are emptied by their readers (``match_finish`` its keys,
    ``pair_thresholds`` the histogram) instead of cleared before each search: a search run
    on its own again, after a tracked frame, gives the same pairs and the same histogram
    (not twice it), the chunked search (CUDA's, run here on the CPU) the same pairs as the
    bounded one, and leaves every key empty."""
    from mocap.kernels import correspond as kk

    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("full_body")
    tr = Tracker(model, seq.cameras, config=TrackerConfig(iterations=6, sampling=False), device="cpu")
    M0, th0 = tr.initial_pose(seq, None, 0)
    tr.track_frame(M0, th0, masks=seq.masks(0))
    sv = tr.solver
    tr._pose_and_render()

    def search(chunk):
        sv.match_chunk = chunk
        sv.match(tr.dcams, tr.img_count, tr.rim.batched["points"], tr.rim.batched["count"], tr.rim.batched["uv"],
                 tr.M_R, tr.M_t)
        return [a.numpy().copy() for a in (sv.pair_rim, sv.pair_dist, sv.hist)]

    first = search(0)
    assert first[2].sum() > 100
    for chunk in (0, 64, 64):
        again = search(chunk)
        np.testing.assert_array_equal(again[0], first[0])
        np.testing.assert_allclose(again[1], first[1], rtol=1e-6)
        np.testing.assert_array_equal(again[2], first[2])
    assert np.all(sv._keys.numpy() == kk.NO_KEY)
