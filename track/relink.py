"""Identity decisions of the tracker after glitches and gaps (track.tracking calls these on its state):

- :func:`link_3d`: unlinked tracks against the frame's new points by their predictions (stage 3);
- :func:`vote`: a track seen once moves as its neighbours' candidate displacements agree;
- :func:`rigid_ok` / :func:`gap_link_ok`: a link after a jump or a gap must suit the rigid group;
- :func:`skip_glitch`: a track whose last point was a one-frame spike is found on the prediction that
  skips it;
- :func:`relink_by_group`: lost tracks re-found by their rigid group within the re-link window.

The arrays ``X`` (T, 3) mm, ``obs`` (C, T), ``res`` (T,) px and ``linked`` (T,) are this frame's links,
updated in place; ``new`` the frame's new points, ``taken`` (Q,) the ones already used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from cagecap.track import ptv
from cagecap.track.correspondence import nearest
from cagecap.track.frame_blobs import Points
from cagecap.track.identity import CLEAR_MARGIN_MM, FIND_PARTNERS, unambiguous, vote_displacements

if TYPE_CHECKING:
    from cagecap.track.tracking import Tracker

_GLITCH_MIN_MM = 5.0     # a skipped point this far off the interpolation of its neighbours was a glitch
_GAP_MOTION_MM = 8.0     # a track back from a short gap: at most this far off its prediction per frame ...
_ERR_SHARE = 2.0         # ... or this many times its usual prediction error, if larger
_GAP_BASE_MM = 4.0       # ... and at most this (or that error) plus what this acceleration can add in the gap:
_MAX_ACCEL_MM_S2 = 30000.0  # a hand's or foot's swing (3 g)
_MOTION_FRAMES = 2       # ... for gaps up to this long, also when its rigid group finds it
_OFF_MM = 4.0            # a link this far off its prediction is placed by its group's distances alone


def link_3d(trk: Tracker, unl: np.ndarray, pred: np.ndarray, own: np.ndarray, new: Points, taken: np.ndarray,
            X: np.ndarray, obs: np.ndarray, res: np.ndarray, linked: np.ndarray, voted: np.ndarray | None = None
            ) -> None:
    """Unlinked tracks ``unl`` (U,) against the untaken new points by their predictions ``pred`` (T, 3) mm
    (``own`` (T,) own motion known, ``voted`` (U,) prediction set by :func:`vote`), in regions that grow
    with the gap, then enlarged for tracks whose motion is unknown."""
    cfg = trk.cfg
    # the region grows with the gap (prediction error grows with it), but slowly: a lost
    # marker must not be handed a neighbour's point
    base = cfg.search_3d_mm * (1.0 + 0.25 * trk.missing[unl])
    # enlarged regions are for tracks whose motion is unknown: a track with a measured
    # velocity is predicted to a few mm, and a neighbour 40 mm away is not it
    known = own[unl] | trk.vel_ok[unl] | (False if voted is None else voted)
    wide = base * np.where(known, 1.0, cfg.search_scale)
    # lost past the predicted gap: only its rigid group finds it again (relink_by_group)
    active = unl[trk.missing[unl] <= cfg.max_gap_frames]
    for radius in (base, wide):
        todo = active[~linked[active]]
        free = np.flatnonzero(~taken)
        if todo.size == 0 or free.size == 0:
            break
        r = radius[np.searchsorted(unl, todo)]
        a = ptv.match(pred[todo], new.X[free], r)
        # tracks back from a gap only take points of >= 3 cameras (see the fast path)
        weak = (a >= 0) & (trk.missing[todo] > 0)
        weak[weak] = new.support[free[a[weak]]] < 3
        a[weak] = -1
        # a two-view point continues a track only as close as in the fast path
        two_v = (a >= 0)
        two_v[two_v] = new.support[free[a[two_v]]] < 3
        bad_res = np.zeros_like(two_v)
        bad_res[two_v] = new.residual[free[a[two_v]]] > cfg.two_camera_residual_px
        a[bad_res] = -1
        two_v &= ~bad_res
        if two_v.any():
            d2 = np.linalg.norm(new.X[free[a[two_v]]] - pred[todo[two_v]], axis=1)
            a[np.flatnonzero(two_v)[d2 > 2.0 * cfg.two_camera_jump_mm]] = -1
        a = unambiguous(a, trk.missing[todo], free, pred[todo], new.X)
        hit = np.flatnonzero(a >= 0)
        hit = hit[new.support[free[a[hit]]] >= 3]
        if hit.size:  # a neighbour's point keeps other distances to the group than the marker
            a[hit[~rigid_ok(trk, todo[hit], new.X[free[a[hit]]], X, linked)]] = -1
            if voted is None:  # (tracks with a past; a young track's own second point is the vote's)
                jump = hit[(a[hit] >= 0) & (trk.missing[todo[hit]] == 0)]
                jump = jump[np.linalg.norm(new.X[free[a[jump]]] - pred[todo[jump]], axis=1)
                            > np.maximum(_GAP_BASE_MM, _ERR_SHARE * trk.err[todo[jump]])]
                a[jump[young_rival(trk, todo[jump], new.X[free[a[jump]]], X, linked)]] = -1
            hit = hit[(a[hit] >= 0) & (trk.missing[todo[hit]] > 0)]
            a[hit[~gap_link_ok(trk, todo[hit], new.X[free[a[hit]]], X, linked, pred)]] = -1
        got = a >= 0
        tr, pt = todo[got], free[a[got]]
        X[tr], obs[:, tr], res[tr] = new.X[pt], new.obs[:, pt], new.residual[pt]
        linked[tr] = True
        taken[pt] = True


def vote(trk: Tracker, rows: np.ndarray, pred: np.ndarray, P: np.ndarray, X: np.ndarray, linked: np.ndarray
         ) -> np.ndarray:
    """Tracks seen once (``rows``): their next point by the vote of their neighbours' motion
    (:func:`~cagecap.track.identity.vote_displacements`); ``pred`` set to the chosen point, NaN for
    tracks ended as ambiguous.  -> (L,) bool prediction set from the vote."""
    k = np.flatnonzero(linked & trk.vel_ok & (trk.missing == 0))
    choice, drop = vote_displacements(trk.hist[rows, 2], P, trk.hist[k, 2], X[k] - trk.hist[k, 2], trk.cfg)
    pred[rows[choice >= 0]] = P[choice[choice >= 0]]
    pred[rows[drop]] = np.nan  # matches nothing; ended as an unconfirmed track
    trk.confirmed[rows[drop]] = False
    return choice >= 0

def gap_link_ok(trk: Tracker, rows: np.ndarray, P: np.ndarray, X: np.ndarray, linked: np.ndarray, pred: np.ndarray
                ) -> np.ndarray:
    """(L,) tracks back from a gap, (L, 3) their points mm, (T, 3) this frame's predictions -> (L,) bool
    the link stands (:meth:`~cagecap.track.identity.RigidGroups.gap_link_ok`)."""
    # (the tracks kept past the re-link window compete only among the new points: relink_by_group)
    lost = np.union1d(np.flatnonzero(~linked & trk.confirmed & (trk.missing >= 1)
                                     & (trk.missing <= trk.relink_frames)), rows)
    # a cluster neighbour that ended may be back as a new id: once as many new ids are in the track's
    # group as neighbours ended, none is missing any more
    orphan = trk.orphan[rows] > 0
    if orphan.any():
        cfg = trk.cfg
        part, _ = trk.groups.partners(rows[orphan], trk.born > 0, cfg.rigid_min_frames, cfg.rigid_std_mm)
        orphan[orphan] = part.sum(axis=1) < trk.orphan[rows[orphan]]
    ok: np.ndarray = trk.groups.gap_link_ok(trk.cfg, rows, lost, P, X, linked, orphan, trk.missing, pred)
    # a point off the track's prediction (by ``_OFF_MM`` and twice its usual error) is placed by the distances
    # alone: there the tracks kept past the window compete too -- one whose group fits the point about as
    # well may be that marker, back after its longer gap (a new id, not a guess)
    off = np.linalg.norm(P - pred[rows], axis=1) > np.maximum(_OFF_MM, _ERR_SHARE * trk.err[rows])
    off = np.flatnonzero(ok & off)
    if off.size:
        kept = np.flatnonzero(~linked & trk.confirmed & (trk.missing > trk.relink_frames))
        if kept.size:
            ok[off] = trk.groups.gap_link_ok(trk.cfg, rows[off], np.union1d(lost, kept), P[off], X, linked,
                                             orphan[off], trk.missing, pred)
    ok &= moves_ok(trk, rows, P, pred)
    # with no rigid partner measured, only the prediction speaks for the link: after a gap past the 2D
    # fast path's few frames it has drifted too far to tell the marker from another one lost longer that
    # can have come back there (a new id, not a guess; markers lost together are told apart by their
    # predictions, as in a blackout)
    far = np.flatnonzero(ok & (trk.missing[rows] > _MOTION_FRAMES))
    if far.size:
        cfg = trk.cfg
        part, _ = trk.groups.partners(rows[far], linked, cfg.rigid_min_frames, cfg.rigid_std_mm)
        far = far[~part.any(axis=1)]
        other = np.flatnonzero(~linked & trk.confirmed & (trk.missing > 0))
        if far.size and other.size:
            m = trk.missing[other]
            reach = np.linalg.norm(P[far][:, None, :] - trk.last_X[other][None, :, :], axis=2) \
                <= (cfg.max_speed_mm_per_frame * (m + 1.0))[None, :]
            longer = m[None, :] > trk.missing[rows[far]][:, None]
            ok[far[(reach & longer).any(axis=1)]] = False
    return ok


def moves_ok(trk: Tracker, rows: np.ndarray, P: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(L,) tracks lost for a few frames, (L, 3) candidate points, (T, 3) predictions mm -> (L,) bool the
    point is where the track's motion can have taken it: within max(``_GAP_MOTION_MM``, twice its usual
    prediction error) per frame since its last measurement, and (at high frame rates, where a frame is
    short) within what ``_MAX_ACCEL_MM_S2`` can have moved it off a constant-velocity path in that time
    plus max(``_GAP_BASE_MM``, twice that error).  Distances alone place a point only on a
    sphere or circle around one or two partners, where a cluster neighbour coming back may sit by
    chance; the prediction of a short gap still tells them apart.  (Tracks lost longer than
    ``max_gap_frames`` have no prediction: True.)"""
    m = trk.missing[rows]
    err = _ERR_SHARE * trk.err[rows]
    t = (m + 1.0) / trk.fps
    gate = np.minimum(np.maximum(_GAP_MOTION_MM, err) * (m + 1), np.maximum(_GAP_BASE_MM, err)
                      + 0.5 * _MAX_ACCEL_MM_S2 * t * t)
    return (m > trk.cfg.max_gap_frames) | (np.linalg.norm(P - pred[rows], axis=1) <= gate)

def rigid_ok(trk: Tracker, rows: np.ndarray, P: np.ndarray, X: np.ndarray, linked: np.ndarray) -> np.ndarray:
    """(L,) track rows, (L, 3) their candidate points mm -> (L,) bool: the rigid group (measured
    in this frame, ``X`` (T, 3), ``linked`` (T,)) agrees, or cannot judge; and no marker of the group
    that is not linked now fits the point clearly better (it is that one, e.g. back after a
    one-frame occlusion where a neighbour's spike landed)."""
    cfg = trk.cfg
    if rows.size == 0:
        return np.ones(0, bool)
    g = trk.groups
    n_part = np.zeros(rows.size, np.int64)
    r = g.own_residual(rows, P, X, linked, cfg.rigid_min_frames, cfg.rigid_std_mm, n_part)
    off = r > cfg.rigid_tolerance_mm
    # a group that deforms among itself (a joint between its members that starts to move) cannot judge
    ok = ~off | ~g.holds(cfg, rows, X, linked, off)
    # a point the group fits within the margin cannot be fitted clearly better by another; but one
    # partner alone fixes only a sphere around it, on which a cluster neighbour may sit as well: then
    # the point must fit clearly better than every unlinked member of the group (a new id, not a guess)
    weak = n_part < FIND_PARTNERS
    judged = np.flatnonzero(ok & ((r > CLEAR_MARGIN_MM) | (weak & (r >= 0))))
    if judged.size:
        mates, _ = g.partners(rows[judged], ~linked, cfg.rigid_min_frames, cfg.rigid_std_mm)
        cand = np.flatnonzero(mates.any(axis=0))
        if cand.size:
            ref = linked.copy()
            ref[rows] = False  # (the points judged are no reference for each other)
            R = g.residual(cand, P[judged], X, ref, cfg.rigid_min_frames, cfg.rigid_std_mm)  # (A, J)
            rj = r[judged][None, :]
            rival = np.where(weak[judged][None, :], R <= 2.0 * rj + CLEAR_MARGIN_MM, R + CLEAR_MARGIN_MM < rj)
            better = mates[:, cand].T & (R <= cfg.rigid_tolerance_mm) & rival
            ok[judged[better.any(axis=0)]] = False
    return ok


def young_rival(trk: Tracker, rows: np.ndarray, P: np.ndarray, X: np.ndarray, linked: np.ndarray) -> np.ndarray:
    """(L,) tracks with a past about to take a point off their prediction (a jump after the fast path lost
    them, or the spike-skipping prediction's point), (L, 3) the points mm -> (L,) bool refused: fewer than
    ``FIND_PARTNERS`` members of the track's group measured can place the point, and a track seen once
    (unlinked yet: its second point is chosen after) lies within its vote's region (``search_3d_mm`` x
    ``search_scale``) of it: the point may as well be that new marker's next one (taken from it, the new
    track takes a neighbour's point in turn).  A lost frame is cheap (bridged); a mislink is not."""
    out = np.zeros(rows.size, bool)
    cfg = trk.cfg
    young = np.flatnonzero(~linked & ~trk.vel_ok & (trk.missing == 0))
    if rows.size == 0 or young.size == 0:
        return out
    part, _ = trk.groups.partners(rows, linked, cfg.rigid_min_frames, cfg.rigid_std_mm)
    weak = part.sum(axis=1) < FIND_PARTNERS
    if weak.any():
        d = nearest(P[weak], trk.hist[young, 2])[0]
        out[weak] = d <= cfg.search_3d_mm * cfg.search_scale
    return out


def skip_glitch(trk: Tracker, new: Points, taken: np.ndarray, X: np.ndarray, obs: np.ndarray, res: np.ndarray,
                 linked: np.ndarray) -> np.ndarray:
    """Tracks lost now that had taken a one-frame spike last frame (a point off their prediction, after
    which their acceleration window points off): found again on the prediction that skips last frame.
    -> the rows whose last frame was such a spike (history repaired; bridged in the pending frame)."""
    h = trk.hist
    # (a last point on the track's own prediction was no spike: the track has simply lost its marker now)
    u = np.flatnonzero(~linked & trk.confirmed & (trk.missing == 0) & trk.off)
    u = u[ptv.finite_rows(h[u, 0]) & ptv.finite_rows(h[u, 1])]
    free = np.flatnonzero(~taken & (new.support >= 3))
    if u.size == 0 or free.size == 0:
        return u[:0]
    skip = h[u, 1] + 2.0 * (h[u, 1] - h[u, 0])
    a = ptv.match(skip, new.X[free], trk.cfg.search_3d_mm)
    hit = np.flatnonzero(a >= 0)
    if hit.size:
        hit = hit[rigid_ok(trk, u[hit], new.X[free[a[hit]]], X, linked)]
        hit = hit[~young_rival(trk, u[hit], new.X[free[a[hit]]], X, linked)]
    tr, pt = u[hit], free[a[hit]]
    X[tr], obs[:, tr], res[tr] = new.X[pt], new.obs[:, pt], new.residual[pt]
    linked[tr] = True
    taken[pt] = True
    mid = 0.5 * (h[tr, 1] + X[tr])
    spike = np.linalg.norm(h[tr, 2] - mid, axis=1) > _GLITCH_MIN_MM
    tr, mid = tr[spike], mid[spike]
    trk.hist[tr, 2] = mid  # the window continues from the path, not from the spike
    trk.hist2[tr, :, 2] = np.nan
    for i, x in zip(tr.tolist(), mid):
        trk.glitches[int(trk.ids[i])] += 1
        trk.lag.bridge(int(trk.ids[i]), 1, x[None])
    return tr

def relink_by_group(trk: Tracker, new: Points, taken: np.ndarray, X: np.ndarray, obs: np.ndarray, res: np.ndarray,
                    linked: np.ndarray, pred: np.ndarray) -> None:
    """Lost tracks (up to the re-link window) found again among the new points of >= 3 cameras
    by their rigid group (:meth:`~cagecap.track.identity.RigidGroups.relink`); the tracks lost a
    little longer (kept to tell fragments apart) compete for the points but take none.  A point within
    ``glitch_mm`` of the prediction ``pred`` (T, 3) of a track lost in this very frame may be that
    marker's spike: it waits a frame (the decision lag), when the spike has shown itself or not."""
    cfg = trk.cfg
    lost = np.flatnonzero(~linked & trk.confirmed & (trk.missing >= 1))
    free = np.flatnonzero(~taken & (new.support >= 3))
    just = np.flatnonzero(~linked & trk.confirmed & (trk.missing == 0))
    if just.size and free.size:
        free = free[nearest(new.X[free], pred[just])[0] > cfg.glitch_mm]
    if lost.size == 0 or free.size == 0:
        return
    choice, refused = trk.groups.relink(cfg, lost, new.X[free], X, linked, trk.last_X[lost], trk.missing[lost],
                                        trk.born[lost] < cfg.rigid_min_frames)
    ok = (choice >= 0) & (trk.missing[lost] <= trk.relink_frames)
    # the distances may fit a neighbour's point by chance; after a gap of a frame or two the prediction
    # still tells them apart (later it has drifted too far)
    short = np.flatnonzero(ok & (trk.missing[lost] <= _MOTION_FRAMES))
    if short.size:
        ok[short] = moves_ok(trk, lost[short], new.X[free[choice[short]]], pred)
    # judged by one partner (a sphere) or by stand-ins (a triangle), the point may as well be a lost marker
    # of the track's cluster: a new id, not a guess
    weak = np.flatnonzero(ok)
    if weak.size:
        part, _ = trk.groups.partners(lost[weak], linked, cfg.rigid_min_frames, cfg.rigid_std_mm)
        n_part = part.sum(axis=1)
        weak, n_part = weak[n_part < FIND_PARTNERS], n_part[n_part < FIND_PARTNERS]
    if weak.size:
        # one partner's sphere is doubtful when the track's own prediction is against the point (more than
        # its motion gate off); stand-ins (no partner measured) always are
        has = trk.missing[lost[weak]] <= cfg.max_gap_frames
        against = has & ~moves_ok(trk, lost[weak], new.X[free[choice[weak]]], pred)
        weak = weak[against | (n_part == 0)]
    if weak.size:
        # (a neighbour lost past the re-link window, kept to compete only, may long be back as a new id)
        unl = ~linked & trk.confirmed & (trk.missing <= trk.relink_frames)
        doubt = trk.groups.neighbour_doubt(cfg, lost[weak], new.X[free[choice[weak]]], X, linked, unl, trk.missing,
                                           pred)
        ok[weak[doubt]] = False
        refused += int(np.count_nonzero(doubt))
    trk.refused += refused
    tr, pt = lost[ok], free[choice[ok]]
    X[tr], obs[:, tr], res[tr] = new.X[pt], new.obs[:, pt], new.residual[pt]
    linked[tr] = True
    taken[pt] = True


def drop_spike_births(trk: Tracker, young: np.ndarray, linked: np.ndarray) -> np.ndarray:
    """Tracks seen once ``young`` (Y,) -> those that go on.  A birth held because a track had just been
    lost near it ends when that track is found again now, after that one frame: it was the track's
    one-frame spike (left alone it would take the next spike or a neighbour's point)."""
    held = young[~trk.confirmed[young]]
    back = np.flatnonzero(linked & (trk.missing == 1))
    if held.size == 0 or back.size == 0:
        return young
    # hist[:, 2]: where the found track was predicted in the frame of the birth
    spike = held[nearest(trk.hist[held, 2], trk.hist[back, 2])[0] <= trk.cfg.glitch_mm]
    return np.setdiff1d(young, spike)
