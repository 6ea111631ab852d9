import math

import numpy as np
import pytest

from monoprior.io import InputError
from monoprior.io import frame_selection as fs


def _line(n, step, axis=0):
    """Straight-line trajectory, ``step`` metres per frame along ``axis``, no rotation."""
    poses = np.repeat(np.eye(4)[None], n, 0)
    poses[:, axis, 3] = np.arange(n) * step
    return poses


def _rot_z(deg):
    T = np.eye(4)
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def test_keyframe_thresholds_translation():
    buf = fs.KeyframeBuffer()
    assert buf.try_new_keyframe(np.eye(4), 0) == fs.FIRST_FRAME
    T = np.eye(4)
    T[0, 3] = 0.09  # below 0.1 m: not a keyframe
    assert buf.try_new_keyframe(T, 1) == fs.NOT_KEYFRAME
    T[0, 3] = 0.101
    assert buf.try_new_keyframe(T, 2) == fs.NEW_KEYFRAME
    # distance is measured to the *last keyframe* (0.101), not to the first frame
    T2 = T.copy()
    T2[0, 3] = 0.15
    assert buf.try_new_keyframe(T2, 3) == fs.NOT_KEYFRAME
    assert [idx for _, idx in buf.buffer] == [0, 2]


def test_keyframe_thresholds_rotation():
    # pure rotation: R-measure = sqrt(2 (1 - (1 + 2 cos a) / 3)) = sqrt(4/3 (1 - cos a))
    a_thr = math.degrees(math.acos(1 - 0.1**2 * 3 / 4))  # ~4.97 degrees gives R-measure 0.1
    buf = fs.KeyframeBuffer()
    buf.try_new_keyframe(np.eye(4), 0)
    assert buf.try_new_keyframe(_rot_z(a_thr - 0.2), 1) == fs.NOT_KEYFRAME
    assert buf.try_new_keyframe(_rot_z(a_thr + 0.2), 2) == fs.NEW_KEYFRAME


def test_buffer_sources_by_penalty_and_buffer_size():
    # keyframes every 0.1 m along x: the best source is at 0.15 m... candidates at 0.1 and 0.2 m:
    # penalty 5 * 0.05^2 = 0.0125 (short) vs 0.05^2 = 0.0025 (long) -> 0.2 m wins.
    buf = fs.KeyframeBuffer(buffer_size=5)
    for i, T in enumerate(_line(12, 0.1001)):
        buf.try_new_keyframe(T, i)
    assert len(buf) == 5  # buffer size honoured
    srcs = buf.get_sources(7)
    assert srcs[0] == 9  # 0.2 m back
    assert srcs[1] == 10  # 0.1 m back
    assert set(srcs) == {7, 8, 9, 10}  # only 4 earlier keyframes remain in a buffer of 5


def test_tracking_lost_resets_buffer():
    buf = fs.KeyframeBuffer()
    buf.try_new_keyframe(np.eye(4), 0)
    bad = np.full((4, 4), np.nan)
    codes = [buf.try_new_keyframe(bad, 1 + k) for k in range(32)]
    assert codes[:30] == [fs.POSE_MISSING] * 30
    assert codes[30] == fs.TRACKING_LOST and codes[31] == fs.STILL_LOST
    assert len(buf) == 0
    assert buf.try_new_keyframe(np.eye(4), 40) == fs.FIRST_FRAME


def test_online_tuples_causal_and_spacing():
    poses = _line(200, 0.0201)  # a keyframe every 5 frames (0.1005 m; 4 frames are 0.0804 m)
    tuples = fs.select_online_tuples(poses, num_sources=7)
    kfs = [kf for kf, _ in tuples]
    assert kfs == list(range(5, 200, 5))
    for kf, srcs in tuples:
        assert len(srcs) == 7
        assert all(s < kf for s in srcs)  # causal
    # late keyframes: the 7 lowest-penalty buffer keyframes, best first: 0.201 m back (penalty
    # 0.051^2), then 0.1005 m (5 * 0.0495^2), then 0.3015 m (0.1515^2)
    kf, srcs = tuples[-1]
    assert srcs[:3] == [kf - 10, kf - 5, kf - 15]
    assert all((kf - s) % 5 == 0 for s in srcs)


def test_online_tuples_padding_is_causal_and_seeded():
    poses = _line(40, 0.0201)
    a = fs.select_online_tuples(poses, seed=1)
    b = fs.select_online_tuples(poses, seed=1)
    assert a == b
    kf, srcs = a[0]
    assert kf == 5 and len(srcs) == 7 and srcs[0] == 0  # the one buffer keyframe comes first
    assert all(0 <= s < kf for s in srcs)
    assert len(set(srcs)) == 5  # frames 0..4 exist before frame 5: all used, then repeats
    unpadded = fs.select_online_tuples(poses, pad=False)
    assert unpadded[0] == (5, [0])


def test_stride_tuples():
    t = fs.stride_tuples(30, stride=2, num_sources=7)
    assert t[0] == (14, [12, 10, 8, 6, 4, 2, 0])
    assert t[-1][0] == 29 and len(t) == 16
    assert all(all(s < kf for s in srcs) for kf, srcs in t)


def test_crawler_spacing_on_straight_line():
    step = 0.01
    poses = _line(300, step)
    cfg = fs.CrawlConfig(passes=((0, 1.0, False),))
    tuples = fs.crawl_training_tuples(poses, cfg)
    assert tuples
    # greedy: the next member is the first frame at >= 0.125 m, i.e. 13 frames (0.13 m) ahead,
    # unless that frame is already used twice; never beyond 0.325 m (32 frames)
    assert tuples[0] == (0, [13, 26, 39, 52, 65, 78, 91])
    assert tuples[1] == (3, [16, 29, 42, 55, 68, 81, 94])  # crawl step 3
    uses = np.zeros(len(poses), int)
    for kf, srcs in tuples:
        chain = [kf] + srcs
        assert len(chain) == 8
        assert np.all(np.diff(chain) >= 13) and np.all(np.diff(chain) <= 32)
        uses[chain] += 1
    assert uses.max() == 2
    assert np.mean([d == 13 for kf, s in tuples for d in np.diff([kf] + s)]) > 0.5
    # backward pass with m = 0.666: spacing ceil(0.08325 / 0.01) = 9, descending indices
    cfg_b = fs.CrawlConfig(passes=((1, 0.666, True),))
    tb = fs.crawl_training_tuples(poses, cfg_b)
    assert tb[0] == (298, [289, 280, 271, 262, 253, 244, 235])


def test_crawler_all_passes_constraints_and_usage():
    rng = np.random.default_rng(0)
    poses = _line(240, 0.015)
    poses[:, 1, 3] += rng.normal(0, 0.002, len(poses))
    tuples = fs.crawl_training_tuples(poses)
    assert len(tuples) > 20
    uses = np.zeros(len(poses), int)
    for kf, srcs in tuples:
        chain = [kf] + srcs
        assert len(set(chain)) == 8
        for a, b in zip(chain[:-1], chain[1:]):
            d, _, t = fs.pose_distance_np(poses[a], poses[b])
            # some multiplier m of the 10 passes admits this step
            assert any(0.125 * m <= d <= 0.325 * m and t >= 0.0625 * m for _, m, _ in fs.DVMVS_CRAWL_PASSES)
        uses[chain] += 1
    assert uses.max() <= 2
    # too-slow motion (0.1 mm per frame) over a short sequence gives no tuple
    assert fs.crawl_training_tuples(_line(100, 1e-4)) == []


def test_tuple_file_round_trip(tmp_path):
    tuples = fs.select_online_tuples(_line(60, 0.0201))
    ids = [f"frame-{i:06d}" for i in range(60)]
    recs = fs.tuples_to_records("scene0707_00", tuples, ids)
    p = tmp_path / "test_eight_view_deepvmvs.txt"
    fs.write_tuple_file(p, recs)
    assert p.read_text().splitlines()[0].split()[:2] == ["scene0707_00", "frame-000005"]
    back = fs.read_tuple_file(p, num_sources=7)
    assert back == recs
    assert not list(tmp_path.glob(".tmp-*"))  # atomic write leaves no temporary


def test_tuple_file_errors(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("scan 1 0 2 3\n\nscan 5\n")
    with pytest.raises(InputError, match=r"bad.txt: line 3"):
        fs.read_tuple_file(p)
    p.write_text("scan 1 0 2 3\n")
    with pytest.raises(InputError, match=r"line 1: 3 source ids, expected 7"):
        fs.read_tuple_file(p, num_sources=7)
    assert len(fs.read_tuple_file(p)) == 1
    with pytest.raises(InputError, match="not found"):
        fs.read_tuple_file(tmp_path / "missing.txt")
    p.write_text("# only a comment\n")
    with pytest.raises(InputError, match="no tuples"):
        fs.read_tuple_file(p)
    with pytest.raises(ValueError):
        fs.write_tuple_file(tmp_path / "x.txt", [fs.TupleRecord("a b", "1", ("0",))])


def test_invalid_poses_never_selected():
    poses = _line(120, 0.0201)
    bad = {7, 33, 34, 61}
    for i in bad:
        poses[i] = np.nan
    online = fs.select_online_tuples(poses)
    crawled = fs.crawl_training_tuples(poses)
    assert len(online) > 15 and len(crawled) > 5
    for kf, srcs in online + crawled:
        assert kf not in bad and not bad & set(srcs)


def test_evenly_spaced_keeps_the_ends_and_the_order():
    from monoprior.io.frame_selection import evenly_spaced

    assert evenly_spaced(list(range(10)), 3) == [0, 4, 9]  # 0, 4.5 -> 4 (round half to even), 9
    assert evenly_spaced("abc", 5) == ["a", "b", "c"] and evenly_spaced([], 3) == [] and evenly_spaced([1, 2], 0) == []
    assert evenly_spaced(range(5, 20), 2) == [5, 19]
