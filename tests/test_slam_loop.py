"""Loop closing: geometric verification edge cases."""
from __future__ import annotations


def test_loop_sim3_ransac_rejects_collinear_inliers_instead_of_raising() -> None:
    """Found on a 20-min dive: a loop candidate whose matched points all lie on a line made the
    final Umeyama refit raise and killed the run; it must just not be a loop."""
    import numpy as np

    from vbm.slam.loop_closing import _sim3_ransac

    s = np.linspace(0.0, 1.0, 40)
    A = np.column_stack([s, 2 * s, -s]) + 1.0
    B = 2.0 * A + np.array([0.5, -0.2, 0.1])
    S, inl = _sim3_ransac(A, B, 50, np.full(len(A), 0.01), np.random.default_rng(0))
    assert S is None and not inl.any()
    # a well-spread set still gives the Sim(3)
    A2 = np.random.default_rng(1).normal(size=(40, 3))
    S2, inl2 = _sim3_ransac(A2, 2.0 * A2 + 0.3, 50, np.full(40, 0.01), np.random.default_rng(0))
    assert S2 is not None and inl2.all() and abs(np.cbrt(np.linalg.det(S2[:3, :3])) - 2.0) < 1e-9


def _down_looking(c: "np.ndarray") -> "np.ndarray":
    """T_cw of a camera at centre c looking along world −z (x right, y down in the image)."""
    import numpy as np

    R = np.diag([1.0, -1.0, -1.0])          # camera axes in world: x, −y, −z
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c
    return T


def test_nearby_keyframes_finds_the_side_step_revisit_and_skips_the_excluded() -> None:
    import numpy as np

    from vbm.slam.loop_closing import nearby_keyframes
    from vbm.slam.map import Map

    m = Map()
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-5, 5, 400), rng.uniform(-5, 5, 400), np.zeros(400)])
    ids = m.add_points(ground, np.zeros((400, 32), np.uint8), np.zeros((400, 3), np.uint8))
    centres = [(0, 0, 2), (1.2, 0, 2), (0.3, 0.2, 2), (3, 0, 2), (0.1, 0.1, 2)]
    kfs = [m.new_keyframe(i, float(i), _down_looking(np.array(c, float))) for i, c in enumerate(centres)]
    for kf in kfs:
        m.add_observations(kf, ids, np.zeros((400, 2)))
    cur = m.new_keyframe(9, 9.0, _down_looking(np.array([0.05, 0.0, 2.0])))
    m.add_observations(cur, ids, np.zeros((400, 2)))
    # scene depth 2 m, radius 0.5 × 2 m: kf 0 (0.05 m), 4, 2 are near; 1 (1.15 m) and 3 (2.95 m) are not
    assert nearby_keyframes(m, cur, set(), 0.5, 30.0, 5) == [0, 4, 2]
    assert nearby_keyframes(m, cur, {0}, 0.5, 30.0, 2) == [4, 2]
    # a camera at the same place looking sideways is not a revisit of the same view
    tilted = _down_looking(np.array([0.0, 0.05, 2.0]))
    a = np.deg2rad(60.0)
    tilted[:3, :3] = tilted[:3, :3] @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    tilted[:3, 3] = -tilted[:3, :3] @ np.array([0.0, 0.05, 2.0])
    kt = m.new_keyframe(10, 10.0, tilted)
    m.add_observations(kt, ids, np.zeros((400, 2)))
    assert kt.id not in nearby_keyframes(m, cur, set(), 0.5, 30.0, 10)


def test_loop_verification_grows_a_thin_match_set_by_projection() -> None:
    """Two keyframes sharing only 20 descriptor matches (a side-step revisit) still close the loop
    once the loop side's map is projected through the tentative Sim(3); without that step they do not."""
    import numpy as np

    from vbm.geometry.lie import so3_exp
    from vbm.slam import default_config
    from vbm.slam.loop_closing import verify
    from vbm.slam.map import Map
    from vbm.slam.tracking import project

    rng = np.random.default_rng(3)
    n = 120
    Xc = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n), rng.uniform(1.5, 2.5, n)])
    R = so3_exp(np.array([0.02, -0.03, 0.05]))
    s, t = 1.1, np.array([0.3, -0.1, 0.05])
    Xl = s * Xc @ R.T + t                                  # the loop side: drifted by a Sim(3)
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    m = Map()
    lid = m.add_points(Xl, desc, np.zeros((n, 3), np.uint8))
    cid = m.add_points(Xc, desc, np.zeros((n, 3), np.uint8))
    T_c = np.eye(4)
    T_c[:3, :3] = R.T
    T_c[:3, 3] = -R.T @ t                                   # sees Xl as s·Xc
    cand = m.new_keyframe(0, 0.0, T_c)
    xl, _ = project(T_c, Xl)
    m.add_observations(cand, lid, xl)
    cand.kp_xn, cand.desc, cand.kp_pid = xl[:20], desc[:20], lid[:20]   # only 20 keypoints described
    cur = m.new_keyframe(50, 5.0, np.eye(4))
    xc, _ = project(np.eye(4), Xc)
    m.add_observations(cur, cid, xc)
    cur.kp_xn, cur.desc, cur.kp_pid = xc, desc, cid
    cfg = dict(default_config()["loop_closing"])
    loop = verify(m, cur, cand, 500.0, cfg)
    assert loop is not None and loop.n_inliers >= 0.95 * n
    scale = np.cbrt(np.linalg.det(loop.S[:3, :3]))
    assert abs(scale - s) < 1e-6 and np.allclose(loop.S[:3, 3], t, atol=1e-6)
    assert set(map(tuple, loop.pairs.tolist())) <= set(zip(cid.tolist(), lid.tolist()))
    assert verify(m, cur, cand, 500.0, {**cfg, "min_initial_inliers": cfg["min_inliers"]}) is None


def test_batched_minimal_sim3_equals_umeyama_per_sample() -> None:
    import numpy as np

    from vbm.geometry.umeyama import umeyama_alignment
    from vbm.slam.loop_closing import _distinct_triples, _minimal_sim3_batch

    rng = np.random.default_rng(7)
    A = rng.normal(size=(60, 3))
    B = 0.7 * A @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T + 1.0 + 0.05 * rng.normal(size=(60, 3))
    idx = _distinct_triples(60, 40, rng)
    assert idx.shape == (40, 3) and np.all((idx[:, 0] != idx[:, 1]) & (idx[:, 1] != idx[:, 2]) & (idx[:, 0] != idx[:, 2]))
    R, t, s = _minimal_sim3_batch(A, B, idx)
    assert len(s) == 40
    for k in range(40):
        R1, t1, s1 = umeyama_alignment(A[idx[k]], B[idx[k]], with_scale=True)
        assert np.allclose(R[k], R1, atol=1e-9) and np.allclose(t[k], t1, atol=1e-9) and abs(s[k] - s1) < 1e-9


def test_loop_sim3_inliers_are_judged_by_reprojection_not_by_the_maps_depth_errors() -> None:
    """A revisit where the loop side's points carry the depth errors of a short-baseline map (4 %
    of the depth along its rays: a low-frame-rate map's first triangulations): their images agree,
    so the loop holds with every pair (ORB-SLAM's Sim3Solver test); a 3D distance within 3 px at the
    depth refuses it. Shuffled matches are still refused."""
    import numpy as np

    from vbm.geometry.lie import so3_exp
    from vbm.slam import default_config
    from vbm.slam.loop_closing import verify
    from vbm.slam.map import Map
    from vbm.slam.tracking import project

    rng = np.random.default_rng(4)
    n = 150
    Xc = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n), rng.uniform(1.5, 2.5, n)])
    R = so3_exp(np.array([0.02, -0.03, 3.1]))              # the next survey line, flown the other way
    s, t = 0.8, np.array([0.3, -0.1, 0.05])
    T_c = np.eye(4)
    T_c[:3, :3] = R.T
    T_c[:3, 3] = -R.T @ t                                   # the loop keyframe sees s·Xc where cur sees Xc
    Xl = s * Xc @ R.T + t
    C_l = -T_c[:3, :3].T @ T_c[:3, 3]
    Xl = C_l + (Xl - C_l) * (1 + rng.normal(0, 0.04, n))[:, None]   # depth errors along the loop camera's rays
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)

    def build(desc_l: np.ndarray) -> tuple:
        m = Map()
        lid = m.add_points(Xl, desc_l, np.zeros((n, 3), np.uint8))
        cid = m.add_points(Xc, desc, np.zeros((n, 3), np.uint8))
        cand = m.new_keyframe(0, 0.0, T_c)
        xl, _ = project(T_c, Xl)
        m.add_observations(cand, lid, xl)
        cand.kp_xn, cand.desc, cand.kp_pid = xl, desc_l, lid
        cur = m.new_keyframe(50, 5.0, np.eye(4))
        xc, _ = project(np.eye(4), Xc)
        m.add_observations(cur, cid, xc)
        cur.kp_xn, cur.desc, cur.kp_pid = xc, desc, cid
        return m, cur, cand

    cfg = dict(default_config()["loop_closing"])
    assert cfg["final_sim3_check"] == "reprojection"        # the final pass over map pairs
    cfg["sim3_check"] = cfg["final_sim3_check"]
    m, cur, cand = build(desc)
    loop = verify(m, cur, cand, 500.0, cfg)
    assert loop is not None and loop.n_inliers >= 0.9 * n
    assert abs(np.cbrt(np.linalg.det(loop.S[:3, :3])) / s - 1) < 0.02
    assert verify(m, cur, cand, 500.0, {**cfg, "sim3_check": "3d"}) is None
    m, cur, cand = build(desc[rng.permutation(n)])          # every match wrong
    assert verify(m, cur, cand, 500.0, cfg) is None


def _fuse_points_pairwise(m, pairs):
    """``vbm.slam.loop_closing.fuse_points`` as it was before 52b63b1, editing the keyframes' arrays pair by pair
    through ``Map``'s own methods: the reference ``fuse_points`` is compared with."""
    import numpy as np

    n = 0
    for pc, pl in pairs.tolist():
        if pc == pl or not (m.alive[pc] and m.alive[pl]):
            continue
        for k in list(m.point_kfs[pc]):
            kf = m.keyframes.get(k)
            if kf is None:
                continue
            sel = kf.pids == pc
            if not sel.any():
                continue
            xn = kf.xn[sel][:1]
            m.remove_observation(kf, np.array([pc]))
            if k not in m.point_kfs[pl]:
                m.add_observations(kf, np.array([pl]), xn)
            kf.kp_pid[kf.kp_pid == pc] = pl
        m.kill_points(np.array([pc]))
        n += 1
    return n


def test_fuse_points_edits_the_keyframes_as_fusing_pair_by_pair_does() -> None:
    """``fuse_points`` edits each keyframe's arrays once per call: observations, their order and
    positions, keypoint labels, the points' keyframe lists, covisibility and which points die are
    those of editing them pair by pair (``_fuse_points_pairwise``), on random maps with chains
    (a into b, then b into c), repeated and dead points, duplicate observations in a keyframe and
    keyframes listed for a point they no longer observe."""
    import copy

    import numpy as np

    from vbm.slam.loop_closing import fuse_points
    from vbm.slam.map import Map

    for seed in range(12):
        rng = np.random.default_rng(seed)
        m = Map(capacity=64)
        n_pts = 60
        m.add_points(rng.normal(size=(n_pts, 3)), np.zeros((n_pts, 32), np.uint8), np.zeros((n_pts, 3), np.uint8))
        for k in range(8):
            kf = m.new_keyframe(k, float(k), np.eye(4))
            pids = rng.choice(n_pts, size=int(rng.integers(5, 30)), replace=False)
            m.add_observations(kf, pids, rng.normal(size=(len(pids), 2)))
            if k % 3 == 0:                       # a duplicate observation of one point
                kf.pids = np.r_[kf.pids, kf.pids[:1]]
                kf.xn = np.r_[kf.xn, rng.normal(size=(1, 2))]
            kf.kp_pid = np.r_[kf.pids[rng.permutation(len(kf.pids))], np.full(4, -1)]
        m.point_kfs[int(m.keyframes[2].pids[0])].append(5) if int(m.keyframes[2].pids[0]) not in \
            m.keyframes[5].pids.tolist() else None   # a keyframe listed for a point it does not observe
        m.kill_points(np.array([n_pts - 1]))
        pairs = rng.integers(0, n_pts, size=(40, 2))
        pairs[5] = pairs[3][::-1]                # b into a after a into b (skipped: a is dead)
        pairs[7] = [pairs[3][1], pairs[6][1]]    # a chain
        pairs[8] = [4, 4]
        a, b = copy.deepcopy(m), copy.deepcopy(m)
        n_ref = _fuse_points_pairwise(a, pairs.copy())
        done: list[int] = []
        assert fuse_points(b, pairs.copy(), done) == n_ref == len(done)
        assert np.array_equal(a.alive, b.alive)
        assert a.point_kfs == b.point_kfs
        assert {k: dict(c) for k, c in a.covis.items()} == {k: dict(c) for k, c in b.covis.items()}
        for k in a.keyframes:
            ka, kb = a.keyframes[k], b.keyframes[k]
            assert np.array_equal(ka.pids, kb.pids) and ka.pids.dtype == kb.pids.dtype
            assert np.array_equal(ka.xn, kb.xn) and ka.xn.dtype == kb.xn.dtype
            assert np.array_equal(ka.kp_pid, kb.kp_pid)
        # the pairs reported fused are those whose current point died in the call
        assert all(not b.alive[pairs[j][0]] for j in done)


def _two_maps_of_one_seabed(mapped_new: int, seed: int = 4):
    """An older map (segment 0) whose keyframe ``cand`` shows 300 seabed points by its keypoints,
    and a newer map (segment 1, in units 2.5x smaller, turned and shifted) whose keyframe ``kf``,
    0.3 m aside and turned by 170° (a lawn-mower's next lane), sees the same seabed: every point
    is one of its ~450 keypoints (plus 150 of its own seabed's), but only ``mapped_new`` of them
    show a point of its own map (a 1 fps keyframe's points come from a neighbour of little
    overlap); its map holds 200 of the points the old map holds, seen by its tracks."""
    import numpy as np

    from vbm.geometry.lie import pose_inverse, so3_exp
    from vbm.slam.map import Map
    from vbm.slam.synthetic import look_down_pose
    from vbm.slam.tracking import project

    rng = np.random.default_rng(seed)
    n = 300
    P = np.column_stack([rng.uniform(-0.9, 0.9, n), rng.uniform(-0.7, 0.7, n), rng.normal(0, 0.05, n)])
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    s_new = 1 / 2.5
    S_new_old = np.eye(4)                                  # X_new = S_new_old X_old
    S_new_old[:3, :3] = s_new * so3_exp(np.array([0.1, -0.2, 0.7]))
    S_new_old[:3, 3] = [0.4, -0.2, 0.1]
    m = Map()
    old_ids = m.add_points(P, desc, np.zeros((n, 3), np.uint8), 0)
    T_l = pose_inverse(look_down_pose(0.0, 0.0, 2.0))
    cand = m.new_keyframe(10, 10.0, T_l, 0)
    xl, _ = project(T_l, P)
    m.add_observations(cand, old_ids, xl)
    cand.kp_xn, cand.desc, cand.kp_pid = xl.astype(np.float32), desc, old_ids.copy()
    T_c_old = pose_inverse(look_down_pose(0.3, 0.1, 2.2, yaw=np.deg2rad(170)))   # in the old map's frame
    Pn = P @ S_new_old[:3, :3].T + S_new_old[:3, 3]
    T_c = np.eye(4)
    R_c = T_c_old[:3, :3] @ (S_new_old[:3, :3] / s_new).T
    T_c[:3, :3] = R_c
    T_c[:3, 3] = s_new * T_c_old[:3, 3] - R_c @ S_new_old[:3, 3]
    seen = np.arange(200)
    new_ids = m.add_points(Pn[seen], desc[seen], np.zeros((200, 3), np.uint8), 1)
    kf = m.new_keyframe(50, 50.0, T_c, 1)
    xc, z = project(T_c, Pn)
    assert np.all(z > 0)
    m.add_observations(kf, new_ids, xc[seen])
    other = rng.integers(0, 256, (150, 32), dtype=np.uint8)          # keypoints on seabed the old map never saw
    kf.kp_xn = np.concatenate([xc, rng.uniform(-0.5, 0.5, (150, 2))]).astype(np.float32)
    kf.desc = np.concatenate([desc, other])
    kf.kp_pid = np.full(n + 150, -1, np.int64)
    kf.kp_pid[:mapped_new] = new_ids[:mapped_new]
    return m, kf, cand, s_new, S_new_old


def test_a_keyframe_of_a_thin_map_is_located_in_an_older_map_by_pnp() -> None:
    """Two maps of one seabed whose keyframes share only 25 keypoints that both maps mapped: the 3D–3D
    check cannot merge them (25 pairs, fewer than it needs); the newer map's keyframe, located in the
    older map by PnP from all its keypoints, gives the Sim(3) between the maps (scale from the two
    maps' depths at the same image places) and the point pairs to fuse. A keyframe of another seabed
    (other descriptors) is not located."""
    import numpy as np

    from vbm.slam import default_config
    from vbm.slam.loop_closing import locate_keyframe, verify

    cfg = default_config()
    lc = dict(cfg["loop_closing"])
    m, kf, cand, s_new, S_new_old = _two_maps_of_one_seabed(25)
    why: dict[str, int] = {}
    assert verify(m, kf, cand, 500.0, {**lc, "sim3_check": lc["final_sim3_check"]}, why=why) is None
    assert why == {"few inliers after the projection search": 1}     # 25 pairs < min_inliers (40)
    args = (500.0, lc, cfg["tracking"], cfg["relocalization"]["bridge"], int(cfg["wide_baseline"]["window"]))
    r = locate_keyframe(m, kf, cand, *args)
    assert r is not None and r.n_inliers >= 290
    S_true = np.linalg.inv(S_new_old)                       # X_old = S X_new
    assert np.allclose(r.S, S_true, atol=1e-4)
    assert abs(np.cbrt(np.linalg.det(r.S[:3, :3])) - 1 / s_new) < 1e-4
    assert r.scale_pairs >= 150 and r.scale_error < 1e-3
    assert set(map(tuple, r.pairs.tolist())) == set(zip(kf.kp_pid[:25].tolist(), cand.kp_pid[:25].tolist()))
    # another seabed: none of its descriptors are the old map's
    m2, kf2, cand2, _, _ = _two_maps_of_one_seabed(25)
    kf2.desc = np.random.default_rng(9).integers(0, 256, kf2.desc.shape, dtype=np.uint8)
    why2: dict[str, int] = {}
    assert locate_keyframe(m2, kf2, cand2, *args, why=why2) is None and sum(why2.values()) == 1


def test_the_final_pass_merges_a_map_by_its_keyframe_located_by_pnp() -> None:
    """``Atlas._merge_by_pnp``: the newer map moves into the older one's frame (its keyframe where the
    older map puts it, its points on the older map's, the 25 pairs fused), keeps a gauge of its own in
    global BA, and run.json's merge says how it was found."""
    import numpy as np

    from vbm.geometry.lie import pose_inverse
    from vbm.slam import default_config
    from vbm.slam.atlas import Atlas
    from vbm.slam.synthetic import look_down_pose

    cfg = default_config()
    m, kf, cand, _, S_new_old = _two_maps_of_one_seabed(25)
    atlas = Atlas(m, cfg)
    atlas._next_label = 2
    atlas.segment_first_kf = {0: cand.id, 1: kf.id}
    around: list = []
    assert atlas._merge_by_pnp(1, 0, kf, cand, 500.0, lambda seg, a: around.append((seg, a)))
    assert around == [(0, [kf.id, cand.id])] and atlas.segments() == [0]
    assert np.allclose(kf.T_cw, pose_inverse(look_down_pose(0.3, 0.1, 2.2, yaw=np.deg2rad(170))), atol=1e-4)
    new_pts = np.flatnonzero(m.alive[: m.n_points] & (np.arange(m.n_points) >= 300))
    assert len(new_pts) == 200 - 25                      # the 25 shown by both maps' keypoints fused
    assert np.allclose(m.xyz[new_pts], m.xyz[new_pts - 300], atol=1e-4)   # on the old map's copies
    assert atlas.gauge_kfs == {0: [kf.id]}
    r = atlas.merges[0]
    assert r["map"] == 1 and r["into"] == 0 and r["found"] == "finish, PnP" and r["fused_points"] == 25
