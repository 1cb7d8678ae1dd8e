"""Batched tracking (several sequences in one launch per stage) against one-by-one tracking."""

import dataclasses

import numpy as np
import pytest

import mocap
from _sequences import UnreadableMasks
from mocap.batch import BatchTracker
from mocap.tracker import Tracker, TrackerConfig, TrackerError, TrackResult

BVH = mocap.__file__.replace("__init__.py", "data/cmu_14_14_jumping_jacks.bvh")
CFG = TrackerConfig(iterations=12, fit_build=False)  # the batch keeps the template's build


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("bseq")
    # with images of the empty scene: segmenting slots start from a learnt background
    mocap.synthesize(out, bvh=BVH, frames=6, size=(328, 245), resolution="paper", seed=5, empty_frames=3)
    return out


# three "sessions" of one rig: windows of the sequence, of different lengths, each started
# from its own first frame's ground truth
WINDOWS = [[0, 1, 2], [2, 3, 4, 5], [1, 2]]


def _errors_mm(res, seq):
    gt = seq.ground_truth_joints
    return np.array([[1000 * np.linalg.norm(res.centres[i, j] - gt[n][f]) for j, n in enumerate(res.centre_names)]
                     for i, f in enumerate(res.frames)])


def _close(a: TrackResult, b: TrackResult, seq, device="cpu", again: TrackResult | None = None):
    """``b`` (batched) tracks as ``a`` (one by one); on CUDA within the spread of two
    one-by-one runs (``a``, ``again``)."""
    assert a.frames.tolist() == b.frames.tolist()
    if device == "cpu":
        # the CPU is deterministic: the same poses (issue 8: within 1 mm / 0.1 deg)
        assert np.abs(a.centres - b.centres).max() < 1e-3
        assert np.degrees(np.abs(a.theta - b.theta).max()) < 0.1
    else:
        # CUDA's float32 atomics sum in any order and the weakly observed joints of an ICP
        # that never settles (ankles, hip rotations) carry that into millimetres between
        # any two runs (measured on an H100, 12 iterations at half size: 4 mm): the same
        # errors as far as two one-by-one runs agree, not the same poses
        ea, eb, e2 = (_errors_mm(r, seq).mean() for r in (a, b, again))
        assert abs(eb - ea) <= 2 * abs(e2 - ea) + 1.0


def test_batch_equals_tracking_one_by_one(seq_dir, device, tmp_path):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")  # a partial model: the per-slot contour clipping runs too
    cfg = dataclasses.replace(CFG, sampling=False) if device != "cpu" else CFG
    one = [Tracker(model, seq.cameras, config=cfg, device=device).track(seq, frames=w) for w in WINDOWS]
    again = ([Tracker(model, seq.cameras, config=cfg, device=device).track(seq, frames=w) for w in WINDOWS]
             if device != "cpu" else one)
    outs = [tmp_path / f"s{i}" for i in range(len(WINDOWS))]
    # two slots for three sequences: the third starts in the slot the first frees
    bt = BatchTracker(model, seq.cameras, slots=2, config=cfg, device=device)
    seen = []
    # each step reads its slots' next frames ahead (the reads pending when it ends)
    res = bt.track([seq] * 3, frames=WINDOWS, outs=outs, progress=lambda i, n: seen.append((i, n, sorted(bt._ahead))))
    assert seen[0][2] == [(0, 1), (1, 1)]
    assert seen[-1][2] == [] and not bt._ahead
    seen = [s[:2] for s in seen]
    assert len(res) == 3
    for a, b, a2 in zip(one, res, again):
        _close(a, b, seq, device, a2)
        assert not b.diagnostics["failed"].any()
    assert seen[-1] == (9, 9)
    for o, w in zip(outs, WINDOWS):
        assert TrackResult.load(o).frames.tolist() == w


def test_unreadable_frame_is_held_in_its_slot_only(seq_dir):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    broken = UnreadableMasks(seq, 3, "masks/cam_01/000003.png: cannot read")
    model = mocap.load_model("full_body")
    bt = BatchTracker(model, seq.cameras, slots=2, config=CFG)
    with pytest.warns(UserWarning, match="frame 3"):
        res = bt.track([broken, seq], frames=[[2, 3, 4], [2, 3, 4]])
    assert res[0].diagnostics["failed"].tolist() == [False, True, False]
    assert not res[1].diagnostics["failed"].any()
    # the held frame keeps the prediction; the next frame tracks again
    gt = seq.ground_truth_joints
    i = res[0].centre_names.index("l_wrist")
    assert 1000 * np.linalg.norm(res[0].centres[2, i] - gt["l_wrist"][4]) < 30.0


def test_a_sequence_without_a_start_is_left_out_and_the_others_tracked(seq_dir, tmp_path):
    """A session whose start fails (here: joint centres naming too few joints; in a batch of
    recorded sessions, one whose automatic start finds no silhouette) is reported and
    skipped; the batch goes on with the next in that slot."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    bt = BatchTracker(mocap.load_model("full_body"), seq.cameras, slots=1, config=CFG)
    gt = seq.ground_truth_joints
    bad = {"pelvis": gt["pelvis"][0]}
    outs = [tmp_path / "bad", tmp_path / "good"]
    res = bt.track([seq, seq], inits=[bad, None], frames=[[0, 1], [0, 1]], outs=outs)
    assert res[0] is None and list(bt.start_errors) == [0]
    assert "initial joint centres" in bt.start_errors[0]
    assert res[1].frames.tolist() == [0, 1] and not (tmp_path / "bad").exists()
    i = res[1].centre_names.index("pelvis")
    assert 1000 * np.linalg.norm(res[1].centres[1, i] - gt["pelvis"][1]) < 15.0


def test_interrupted_batch_keeps_finished_frames(seq_dir, tmp_path):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    bt = BatchTracker(mocap.load_model("full_body"), seq.cameras, slots=2, config=CFG)

    def stop(i, n):
        if i >= 4:
            raise KeyboardInterrupt

    outs = [tmp_path / "a", tmp_path / "b"]
    with pytest.raises(KeyboardInterrupt):
        bt.track([seq, seq], frames=[[0, 1, 2, 3], [0, 1, 2, 3]], outs=outs, progress=stop)
    for o in outs:
        assert TrackResult.load(o).frames.tolist() == [0, 1]


def test_batch_checks_its_inputs(seq_dir):
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("full_body")
    bt = BatchTracker(model, seq.cameras, slots=2, config=CFG)
    moved = [dataclasses.replace(c) for c in seq.cameras]
    moved[1] = dataclasses.replace(moved[1], t=moved[1].t + np.array([0.1, 0.0, 0.0]))

    class OtherRig:
        def __getattr__(self, name):
            return getattr(seq, name)

        cameras = moved

    with pytest.raises(TrackerError, match="one calibration"):
        bt.track([seq, OtherRig()])
    with pytest.raises(TrackerError, match="2 entries for 1 sequences"):
        bt.track([seq], frames=[[0], [1]])
    with pytest.raises(TrackerError, match="no sequences"):
        bt.track([])
    with pytest.raises(TrackerError, match="slots"):
        BatchTracker(model, seq.cameras, slots=0)


def test_batched_segmentation_equals_one_by_one(seq_dir):
    seq = mocap.open_sequence(seq_dir, use_masks=False)
    model = mocap.load_model("full_body")
    cfg = dataclasses.replace(CFG, segment_iterations=20, segmentation_rounds=2, background_learn=True)
    windows = [[0, 1], [3, 4], [2, 3]]  # three sequences in two slots: one slot takes a second
    trackers = [Tracker(model, seq.cameras, config=cfg) for _ in windows]
    one = [t.track(seq, frames=w, use_masks=False) for t, w in zip(trackers, windows)]
    bt = BatchTracker(model, seq.cameras, slots=2, config=cfg)
    res = bt.track([seq, seq, seq], frames=windows, use_masks=False)
    for a, b in zip(one, res):
        _close(a, b, seq)
    # each slot's cameras learnt the background as its sequence's tracker did: the empty
    # scene (3 images) and the sequence's frames (the slot of [0, 1] then took [2, 3])
    counts = bt._bg.count.numpy().reshape(2, len(seq.cameras), *bt._bg.shape[1:])
    np.testing.assert_array_equal(counts[0], trackers[2].background.count.numpy())
    np.testing.assert_array_equal(counts[1], trackers[1].background.count.numpy())
    assert counts.max() == 5


def test_batch_learns_the_background_from_sampled_frames_as_one_by_one(tmp_path):
    """No images of the empty scene, a subject walking across the rig: each slot's cameras
    learn the background from frames sampled over its sequence exactly as its sequence's
    own tracker does (Tracker.background_from_frames), and track alike."""
    model = mocap.load_model("full_body", resolution="paper")
    src = tmp_path / "src"
    mocap.synthesize(src, bvh=BVH, frames=1, size=(328, 245), resolution="paper", seed=5)
    gt = np.load(src / "ground_truth" / "pose.npz")
    T = 12
    Ms = np.repeat(gt["M"][:1], T, axis=0)
    Ms[:, 0, 3] += np.linspace(-0.4, 0.4, T)
    out = tmp_path / "walk"
    mocap.synthesize(out, motion=(Ms, np.repeat(gt["theta"][:1], T, axis=0)), model=model, size=(328, 245),
                     background="noise", noise=4.0, seed=5)
    seq = mocap.open_sequence(out, use_masks=False)
    cfg = dataclasses.replace(CFG, segment_iterations=20, segmentation_rounds=1)
    windows = [[0, 1], [4, 5]]
    trackers = [Tracker(model, seq.cameras, config=cfg) for _ in windows]
    one = [t.track(seq, frames=w, use_masks=False) for t, w in zip(trackers, windows)]
    bt = BatchTracker(model, seq.cameras, slots=2, config=cfg)
    res = bt.track([seq, seq], frames=windows, use_masks=False)
    for a, b in zip(one, res):
        _close(a, b, seq)
    counts = bt._bg.count.numpy().reshape(2, len(seq.cameras), *bt._bg.shape[1:])
    for k in range(2):
        np.testing.assert_array_equal(counts[k], trackers[k].background.count.numpy())
    assert 0 < (counts >= 3).mean() < 1  # learnt, but not where the subjects start


def test_batch_holds_an_implausibly_fast_frame(seq_dir):
    """A slot whose fit jumps 0.5 m in one frame (15 m/s at 30 fps) keeps its previous pose
    for that frame (flagged as gated); the other slot and the later frames go on."""
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    bt = BatchTracker(model, seq.cameras, slots=2, config=dataclasses.replace(CFG, sampling=False), device="cpu")
    real = bt._download_poses
    calls = []

    def jumpy():
        M, theta = real()
        calls.append(1)
        if len(calls) == 3:  # frame 2 of both slots: slot 0 jumps (on the device, too)
            M = M.copy()
            M[0, :3, 3] += [0.5, 0.0, 0.0]
            bt._upload_poses(M, theta)
        return M, theta

    bt._download_poses = jumpy
    with pytest.warns(UserWarning, match="sequence 0, frame 2: .*implausibly fast"):
        a, b = bt.track([seq, seq], frames=[[0, 1, 2, 3], [0, 1, 2, 3]])
    assert a.diagnostics["gated"].tolist() == [False, False, True, False]
    assert not b.diagnostics["gated"].any()
    np.testing.assert_array_equal(a.M[2], a.M[1])
    assert np.abs(a.M[3][:3, 3] - a.M[1][:3, 3]).max() < 0.1
    assert np.abs(b.M[2][:3, 3] - b.M[1][:3, 3]).max() < 0.1
