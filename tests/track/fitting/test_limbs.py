"""The per-subtree check of the per-frame fit (limbs.py) on random trees: a limb put in a wrong basin
while the rest of the body fits (the whole-body loss gate cannot see it) is searched again and put
right within a few frames (the search is spread over frames: ``units`` units of work per frame),
against generated truth."""

from __future__ import annotations

import numpy as np
import pytest
from cagecap.track.fitting.kinematics import Kinematics
from test_reinit import _following, _markers, _pose, _random_model


@pytest.mark.parametrize("seed", [51, 52, 53])
def test_a_limb_in_a_wrong_basin_is_searched_again_and_put_right(seed):
    rng = np.random.default_rng(seed)
    m = _random_model(rng, 9)
    kin = Kinematics(m.skeleton)
    sub_size = kin.ancestors[m.marker_joint].sum(axis=0)               # markers in each joint's subtree
    # a limb: the largest subtree that is at most a third of the body (more is the body, not a limb)
    j = int(np.argmax(np.where((np.arange(kin.n_joints) > 0) & (sub_size <= m.n_markers // 3), sub_size, 0)))
    sub = kin.ancestors[m.marker_joint, j]
    i = int(np.flatnonzero((kin.dof_joint == j) & kin.dof_rot)[0])
    q = _pose(rng, m.skeleton)
    step = rng.normal(scale=0.005, size=q.size)
    step[:3] = 3.0
    aided, ids = _following(m, q)
    err, wrong = [], []
    for f in range(30):
        qt = np.clip(q + f * step, m.skeleton.lower, m.skeleton.upper)
        X, J = _markers(kin, m, qt)
        X = X + rng.normal(scale=0.3, size=X.shape)
        if f == 10:  # the limb lands in a wrong basin: its joint turned far off, its markers lose their ids
            st = aided.state
            st.q = st.q.copy()
            st.q[i] = np.clip(st.q[i] + (2.2 if st.q[i] < 0 else -2.2), m.skeleton.lower[i], m.skeleton.upper[i])
            st.q_prev = None
            st.bound = {t: k for t, k in st.bound.items() if not sub[k]}
            ids = np.where(sub, ids + 1000, ids)  # the tracker gives the limb's points new ids
        res = aided.process(ids, X)
        assert res.fitted, f"frame {f}: {aided.counts}"
        err.append(float(np.sqrt(np.mean(np.sum((res.joints - J) ** 2, axis=1)))))
        wrong.append(int(np.sum(sub & (res.track_id != ids))))
    print(f"seed {seed}: joint j{j} ({int(sub.sum())} markers below), joint RMS before {max(err[:10]):.2f} mm, "
          f"at the flip {err[10]:.1f} mm, from 6 frames on {max(err[16:]):.2f} mm; counts {aided.counts}")
    assert max(err[:10]) < 2.0
    assert aided.counts.lost == 0                # the whole-body gate did not see it ...
    assert aided.counts.limb_relocations >= 1    # ... the per-limb check did
    assert max(err[16:]) < 2.0 and max(wrong[16:]) == 0
