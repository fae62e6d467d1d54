"""What keeps a marker's identity across glitches and gaps: the decision lag and the rigid groups.

- :class:`DecisionLag`: a frame is published at once (every marker flagged ``MARKER_PROVISIONAL``
  when the lag is > 0) and kept for ``lag`` more frames, during which the tracker may still
  revise it: a one-frame glitch or a gap of up to ``lag`` frames that the track came back from is
  bridged (the positions interpolated, flagged ``MARKER_PREDICTED | MARKER_BRIDGED``, residual 0).
  Then it is final (:meth:`pop`): recordings are written from final frames.
- :class:`RigidGroups`: per pair of tracks, the count, sum and sum of squares of their distance
  over the frames both were measured, learned online from the take so far; pairs whose distance
  varies by less than ``rigid_std_mm`` are one rigid group (a cluster on one segment).  A marker
  found again after a gap must keep its distances to the group members measured in that frame.

Not here: the linking itself (track.tracking).
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import numpy as np
from cagecap.core.wire import MARKER_BRIDGED, MARKER_PREDICTED, MARKER_PROVISIONAL, MARKER_TWO_CAMERA
from cagecap.track.config import TrackerConfig

_AMBIGUITY_RATIO = 2.0   # a lost track takes a point only when it is this much closer than any other
_RIGID_MAX_MM = 500.0  # markers farther apart than this are not judged as one segment
_LEVER_MM = 100.0      # a pair's distance error is judged per this much of its length (see _lever)
_VOTE_TOL_MM = 6.25    # new tracks' displacements agree within this ...
_VOTE_TOL_SHARE = 0.0  # ... plus this share of their length
_CLUSTER_MM = 100.0    # lost markers this close to one back from a gap could be the one that came back
CLEAR_MARGIN_MM = 1.0  # a re-link is clear when the next candidate's group error is > 2x + this
_RELINK_MAX_MM = 1500.0  # a marker re-found by its rigid group is at most this far from where it was lost
_MIN_PARTNERS = 1      # group members measured in the frame needed to veto a link
FIND_PARTNERS = 2     # ... and to find a lost marker among new points
EARLY_FRAMES = 2       # frames seen together from which a track lost before any group was learned is found


class DecisionLag:
    """The last ``lag`` frames, still revisable; items are TrackFrame-like (ids, X, residual,
    residual_mm, flags arrays)."""

    def __init__(self, lag: int):
        self.lag = int(lag)
        self.pending: deque = deque()
        self.final: list = []
        self.bridged: Counter[int] = Counter()  # id -> frames bridged
        self.retracted = 0  # guessed points made predictions (retract)

    def push(self, frame: object) -> None:
        self.pending.append(frame)
        while len(self.pending) > self.lag:
            self.final.append(self.pending.popleft())

    def pop(self) -> list:
        out, self.final = self.final, []
        return out

    def flush(self) -> list:
        self.final.extend(self.pending)
        self.pending.clear()
        return self.pop()

    def bridge_gap(self, track_id: int, gap: int, before: np.ndarray, after: np.ndarray) -> None:
        """A track found again after ``gap`` frames, (3,) mm before and after: a gap no longer than the
        lag is bridged in the pending frames, linearly between the two measurements."""
        if 0 < gap <= self.lag:
            s = (np.arange(1, gap + 1) / (gap + 1.0))[:, None]
            self.bridge(track_id, gap, (1.0 - s) * before + s * after)

    def bridge(self, track_id: int, back: int, X: np.ndarray) -> int:
        """Replace ``track_id``'s positions in the last ``back`` pending frames (oldest first, ``X``
        (back, 3) mm) by interpolated ones; -> the number of frames changed (the others are final)."""
        n = 0
        frames = list(self.pending)[-back:] if back > 0 else []
        X = X[len(X) - len(frames):]
        for fr, x in zip(frames, X):
            k = np.flatnonzero(fr.ids == track_id)
            if k.size == 0:
                continue
            fr.X[k[0]] = x
            fr.flags[k[0]] = (int(fr.flags[k[0]]) | MARKER_PREDICTED | MARKER_BRIDGED) & ~MARKER_PROVISIONAL & 0xFF
            fr.residual[k[0]] = 0.0
            fr.residual_mm[k[0]] = 0.0
            fr.cameras[:, k[0]] = False
            n += 1
        self.bridged[int(track_id)] += n
        return n

    def retract(self, track_ids: np.ndarray) -> int:
        """The tracks' points in the last pending frame were guesses (a point off the prediction that no
        rigid group could judge, after which the track found nothing): they become predictions (not
        measured, residual -1) -> the number of markers changed."""
        if not self.pending or track_ids.size == 0:
            return 0
        fr = self.pending[-1]
        k = np.flatnonzero(np.isin(fr.ids, track_ids))
        fr.flags[k] = (fr.flags[k] | MARKER_PREDICTED) & (0xFF & ~MARKER_TWO_CAMERA)
        fr.residual[k] = -1.0
        fr.residual_mm[k] = -1.0
        fr.cameras[:, k] = False
        self.retracted += int(k.size)
        return int(k.size)


class RigidGroups:
    """Pairwise distance statistics of the tracks (T, T), rows in the tracker's track order."""

    def __init__(self) -> None:
        self.n = np.zeros((0, 0))
        self.s1 = np.zeros((0, 0))
        self.s2 = np.zeros((0, 0))

    def grow(self, k: int) -> None:
        T = self.n.shape[0] + k
        for name in ("n", "s1", "s2"):
            a = np.zeros((T, T))
            old = getattr(self, name)
            a[:old.shape[0], :old.shape[0]] = old
            setattr(self, name, a)

    def select(self, keep: np.ndarray) -> np.ndarray:
        """Keep the tracks ``keep`` (T,) bool -> (K,) int: per kept one, the cluster neighbours (tracks
        within ``_CLUSTER_MM`` seen together a few frames) it loses with this."""
        gone = np.flatnonzero(~keep)
        kept = np.flatnonzero(keep)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = self.s1[np.ix_(kept, gone)] / self.n[np.ix_(kept, gone)]
        orphaned: np.ndarray = ((self.n[np.ix_(kept, gone)] >= 3) & (mean <= _CLUSTER_MM)).sum(axis=1)
        self.n, self.s1, self.s2 = (a[np.ix_(keep, keep)] for a in (self.n, self.s1, self.s2))
        return orphaned

    def update(self, X: np.ndarray, ok: np.ndarray, weight: float = 1.0, min_frames: int = 10,
               clip_mm: float = 3.0) -> None:
        """(T, 3) mm this frame, (T,) bool measured (and confirmed); ``weight``: the frames this sample
        stands for (the tracker samples every other frame).  Once a pair has ``min_frames``, a sample
        counts at most ``clip_mm`` off its mean (a one-frame spike must not undo a learned group; a pair
        that does not keep its distance stays off by more than that, frame after frame)."""
        if np.count_nonzero(ok) < 2:
            return
        w = ok.astype(np.float64)
        m = np.outer(w, w)
        P = np.where(ok[:, None], X, 0.0)
        sq = np.einsum("ij,ij->i", P, P)
        # |a|^2 + |b|^2 - 2 a.b: one product instead of three differences (mm coordinates: the
        # cancellation costs < 1e-6 mm)
        D = np.sqrt(np.maximum(sq[:, None] + sq[None, :] - 2.0 * (P @ P.T), 0.0))
        # (fmin/fmax pass the NaN means of pairs not yet learned: those samples count as they are)
        mean = np.divide(self.s1, self.n, out=np.full_like(self.s1, np.nan), where=self.n >= min_frames)
        D = np.fmin(np.fmax(D, mean - clip_mm), mean + clip_mm)
        D *= m
        self.n += weight * m
        self.s1 += weight * D
        self.s2 += weight * D * D

    def partners(self, rows: np.ndarray, linked: np.ndarray, min_frames: int, std_mm: float
                 ) -> tuple[np.ndarray, np.ndarray]:
        """(L,) track rows, (T,) bool measured now -> (L, T) bool rigid partners measured now,
        (L, T) their mean distance mm."""
        n = self.n[rows]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = self.s1[rows] / n
            var = self.s2[rows] / n - mean * mean
        part = (n >= min_frames) & (var <= std_mm * std_mm) & (mean <= _RIGID_MAX_MM) & linked[None, :]
        part[np.arange(rows.size), rows] = False
        return part, mean

    def own_residual(self, rows: np.ndarray, P: np.ndarray, X: np.ndarray, linked: np.ndarray, min_frames: int,
                     std_mm: float, counts: np.ndarray | None = None) -> np.ndarray:
        """(L,) track rows and (L, 3) one candidate point each mm, this frame's (T, 3) positions and (T,)
        measured -> (L,) RMS mm of each candidate's distance errors to its track's rigid group (NaN: no
        member measured).  The diagonal of :meth:`residual`, over the learned pairs only (the per-frame
        check of links that jumped: most tracks have no group member to judge).  ``counts`` (L,) int,
        if given, is filled with the number of members measured (the partners of :meth:`partners`)."""
        out = np.full(rows.size, np.nan)
        if counts is not None:
            counts[:] = 0
        n = self.n[rows]
        cand = (n >= min_frames) & linked[None, :]
        cand[np.arange(rows.size), rows] = False
        r, j = np.nonzero(cand)
        if r.size == 0:
            return out
        nn = n[r, j]
        mean = self.s1[rows[r], j] / nn
        rigid = (self.s2[rows[r], j] / nn - mean * mean <= std_mm * std_mm) & (mean <= _RIGID_MAX_MM)
        r, j, mean = r[rigid], j[rigid], mean[rigid]
        e = (np.linalg.norm(P[r] - X[j], axis=1) - mean) / _lever(mean)
        cnt = np.bincount(r, minlength=rows.size)
        if counts is not None:
            counts[:] = cnt
        has = cnt > 0
        out[has] = np.sqrt(np.bincount(r, e * e, rows.size)[has] / cnt[has])
        return out

    def residual(self, rows: np.ndarray, P: np.ndarray, X: np.ndarray, linked: np.ndarray, min_frames: int,
                 std_mm: float, min_partners: int = _MIN_PARTNERS) -> np.ndarray:
        """(L,) track rows, (Q, 3) candidate points mm, (T, 3) this frame's positions, (T,) measured
        -> (L, Q) RMS mm of the candidates' distance errors to each track's rigid group (NaN: fewer
        than ``min_partners`` members measured, the group cannot judge)."""
        part, mean = self.partners(rows, linked, min_frames, std_mm)
        L, Q = rows.size, P.shape[0]
        out = np.full((L, Q), np.nan)
        has = part.sum(axis=1) >= max(1, min_partners)
        if not has.any() or Q == 0:
            return out
        cols = np.flatnonzero(part[has].any(axis=0))
        d = np.linalg.norm(P[:, None, :] - X[cols][None, :, :], axis=2)  # (Q, J)
        m = mean[has][:, cols][:, None, :]
        e = (d[None, :, :] - m) / _lever(m)                                 # (L', Q, J)
        w = part[has][:, cols][:, None, :]
        out[has] = np.sqrt(np.where(w, e * e, 0.0).sum(axis=2) / w.sum(axis=2))
        return out

    def stand_ins(self, rows: np.ndarray, P: np.ndarray, X: np.ndarray, linked: np.ndarray, min_frames: int,
                  std_mm: float) -> np.ndarray:
        """(L,) lost tracks none of whose rigid partners is measured, (Q, 3) candidate points mm -> (L, Q)
        RMS mm of the triangle (candidate, a, b) against (track, j1, j2), NaN where none fits within
        ``CLEAR_MARGIN_MM``.  j1, j2 are two of the track's partners, rigid with each other, lost too;
        a, b are measured tracks never seen with the track nor with j1 / j2 respectively (new ids, born
        while they were lost): the partners back under new ids.  A cluster whose other markers came back
        as new ids would otherwise leave the track nothing to be judged by (and its marker a new id too,
        the cascade of a cluster's returns)."""
        out = np.full((rows.size, P.shape[0]), np.nan)
        T = self.n.shape[0]
        if T == 0 or P.shape[0] == 0:
            return out
        n = self.n
        rigid, mean = self.partners(np.arange(T), np.ones(T, bool), min_frames, std_mm)  # every pair, measured or not
        meas = np.flatnonzero(linked)
        for i, t in enumerate(rows.tolist()):
            J = np.flatnonzero(rigid[t] & ~linked)
            J = J[J != t]
            cand = meas[n[t, meas] == 0]
            if J.size < 2 or cand.size < 2:
                continue
            best = np.full(P.shape[0], np.inf)
            for u in range(J.size):
                for v in range(u + 1, J.size):
                    j1, j2 = int(J[u]), int(J[v])
                    if not rigid[j1, j2]:
                        continue
                    A, B = cand[n[j1, cand] == 0], cand[n[j2, cand] == 0]
                    if A.size == 0 or B.size == 0:
                        continue
                    e12 = (np.linalg.norm(X[A][:, None, :] - X[B][None, :, :], axis=2) - mean[j1, j2]) / _lever(
                        mean[j1, j2])
                    a, b = np.nonzero((np.abs(e12) <= CLEAR_MARGIN_MM) & (A[:, None] != B[None, :]))
                    if a.size == 0:
                        continue
                    d1 = np.linalg.norm(P[None, :, :] - X[A[a]][:, None, :], axis=2)
                    d2 = np.linalg.norm(P[None, :, :] - X[B[b]][:, None, :], axis=2)
                    e1 = (d1 - mean[t, j1]) / _lever(mean[t, j1])
                    e2 = (d2 - mean[t, j2]) / _lever(mean[t, j2])
                    r = np.sqrt((e1 * e1 + e2 * e2 + e12[a, b][:, None] ** 2) / 3.0)  # (pairs, Q)
                    best = np.minimum(best, r.min(axis=0))
            out[i] = np.where(best <= CLEAR_MARGIN_MM, best, np.nan)
        return out

    def holds(self, cfg: TrackerConfig, rows: np.ndarray, X: np.ndarray, linked: np.ndarray,
              which: np.ndarray | None = None) -> np.ndarray:
        """(L,) track rows, this frame's (T, 3) positions mm and (T,) measured -> (L,) bool: each
        track's rigid partners keep their learned distances among themselves now (RMS over the
        partner pairs that are partners too, <= ``cfg.rigid_tolerance_mm``; fewer than two: True).

        Partners are learned from every frame so far: markers across a joint that has not moved yet
        look rigid, and once it moves (the next exercise of a range of motion) their group deforms.
        A group that does not hold itself cannot judge a candidate point.  ``which`` (L,) bool: only
        those rows are looked at (the others: True)."""
        part, _ = self.partners(rows, linked, cfg.rigid_min_frames, cfg.rigid_std_mm)
        out = np.ones(rows.size, bool)
        for i in np.flatnonzero(which if which is not None else out).tolist():
            p = np.flatnonzero(part[i])
            if p.size < 2:
                continue
            pp, mean = self.partners(p, linked, cfg.rigid_min_frames, cfg.rigid_std_mm)
            sub = np.triu(pp[:, p], 1)
            if not sub.any():
                continue
            d = np.linalg.norm(X[p][:, None, :] - X[p][None, :, :], axis=2)
            e = (d - mean[:, p])[sub]
            out[i] = float(np.sqrt(np.mean(e * e))) <= cfg.rigid_tolerance_mm
        return out

    def gap_link_ok(self, cfg: TrackerConfig, rows: np.ndarray, lost: np.ndarray, P: np.ndarray, X: np.ndarray,
                    linked: np.ndarray, orphan: np.ndarray, missing: np.ndarray, pred: np.ndarray) -> np.ndarray:
        """(L,) tracks back from a gap, (L, 3) their points mm, (A,) the lost tracks (``rows`` among them)
        -> (L,) bool the link stands: no other lost track's rigid group fits the point about as well (or
        better), and, where fewer than two members of the track's own group can judge, no marker of its
        cluster (a neighbour within ``_CLUSTER_MM``) lost longer than it (``missing`` (T,) frames) could be
        the one that came back, nor one that ended (``orphan`` (L,)).  Such a neighbour is told apart by
        the predictions ``pred`` (T, 3) mm while it has one (lost for at most ``max_gap_frames``): it
        could not be the one when the point is ``_AMBIGUITY_RATIO`` times farther from its prediction
        than from the track's own (markers lost together, e.g. in a blackout, or a one-frame glitch
        while a cluster neighbour is away)."""
        if rows.size == 0:
            return np.zeros(0, bool)
        R = self.residual(lost, P, X, linked, cfg.rigid_min_frames, cfg.rigid_std_mm)  # (A, L)
        me = lost[:, None] == rows[None, :]
        known = ~np.isnan(R)
        r_self = np.where(me & known, R, np.inf).min(axis=0)
        r_other = np.where(me | ~known, np.inf, R).min(axis=0)
        judged = np.isfinite(r_self)
        ok = np.where(judged, (r_self <= cfg.rigid_tolerance_mm) & (r_other > 2.0 * r_self + CLEAR_MARGIN_MM),
                      r_other > cfg.rigid_tolerance_mm)
        part, _ = self.partners(rows, linked, cfg.rigid_min_frames, cfg.rigid_std_mm)
        weak = part.sum(axis=1) < FIND_PARTNERS
        ok &= ~(weak & orphan)
        blind = np.flatnonzero(ok & weak)
        if blind.size:
            n = self.n[rows[blind]][:, lost]
            with np.errstate(invalid="ignore", divide="ignore"):
                mean = self.s1[rows[blind]][:, lost] / n
            close = (n >= 3) & (mean <= _CLUSTER_MM) & ~me[:, blind].T
            close &= missing[lost][None, :] > missing[rows[blind]][:, None]
            d_own = np.linalg.norm(P[blind] - pred[rows[blind]], axis=1)
            d_other = np.linalg.norm(P[blind][:, None, :] - pred[lost][None, :, :], axis=2)
            apart = (missing[lost] <= cfg.max_gap_frames)[None, :] & (d_other > _AMBIGUITY_RATIO * d_own[:, None]
                                                                      + CLEAR_MARGIN_MM)
            ok[blind] = ~(close & ~apart).any(axis=1)
        return ok

    def neighbour_doubt(self, cfg: TrackerConfig, rows: np.ndarray, P: np.ndarray, X: np.ndarray, linked: np.ndarray,
                        unl: np.ndarray, missing: np.ndarray, pred: np.ndarray) -> np.ndarray:
        """(L,) tracks about to be re-linked by a weak judgement (fewer than ``FIND_PARTNERS`` members of
        their group measured: one partner fixes only a sphere, stand-ins only a triangle), (L, 3) their
        points mm; (T,) unlinked tracks, frames missing, (T, 3) predictions -> (L,) bool doubtful: a
        marker of the track's cluster (a pair distance <= ``_CLUSTER_MM``) is unlinked too -- lost longer
        than the track, or in this very frame (a hand-over the glitch hold did not catch), or for any time
        when no member of the track's group is measured (stand-ins) -- and neither its own group (a
        partner measured whose distance it misses by more than ``rigid_tolerance_mm``) nor its
        prediction (lost <= ``max_gap_frames``, the point ``_AMBIGUITY_RATIO`` times farther from it than
        from the track's own) says the point is not its marker.  Two lost tracks then fit about equally:
        a new id, not a guess."""
        out = np.zeros(rows.size, bool)
        if rows.size == 0:
            return out
        cnt0 = self.partners(rows, linked, cfg.rigid_min_frames, cfg.rigid_std_mm)[0].sum(axis=1)
        n = self.n[rows]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = self.s1[rows] / n
        near = (n >= 3) & (mean <= _CLUSTER_MM) & unl[None, :]
        near[np.arange(rows.size), rows] = False
        r, u = np.nonzero(near)
        if r.size == 0:
            return out
        # the neighbour's own group, where a partner of it is measured, may place the point elsewhere
        cnt = np.zeros(r.size, np.int64)
        e = self.own_residual(u, P[r], X, linked, cfg.rigid_min_frames, cfg.rigid_std_mm, cnt)
        misfit = (cnt > 0) & (e > cfg.rigid_tolerance_mm)
        t = rows[r]
        d_own = np.where(missing[t] <= cfg.max_gap_frames, np.linalg.norm(P[r] - pred[t], axis=1), np.inf)
        d_other = np.linalg.norm(P[r] - pred[u], axis=1)
        apart = (missing[u] <= cfg.max_gap_frames) & (d_other > _AMBIGUITY_RATIO * d_own + CLEAR_MARGIN_MM)
        # (a neighbour lost for a shorter time, not in this very frame, is left to the other tests: with
        # it, the rule cost more fragments than the mislinks it saved)
        doubt = ~misfit & ~apart & ((missing[u] > missing[t]) | (missing[u] == 0) | (cnt0[r] == 0))
        out[r[doubt]] = True
        return out

    def relink(self, cfg: TrackerConfig, lost: np.ndarray, P: np.ndarray, X: np.ndarray, linked: np.ndarray,
               last_X: np.ndarray, missing: np.ndarray, first: np.ndarray) -> tuple[np.ndarray, int]:
        """(L,) lost tracks, (Q, 3) new points mm, this frame's (T, 3) positions and (T,) measured, the
        lost tracks' (L, 3) last positions, (L,) frames missing and (L,) started in the take's first
        ``rigid_min_frames`` -> (L,) index of the point each is
        found at (-1 none), the number of re-links refused.  A track is found at a point whose distances
        to its rigid group agree (``rigid_tolerance_mm``), near where it was lost; a point two lost
        tracks fit about equally well (or a track two points fit) goes to none of them: a new id, not
        a guess."""
        L, Q = lost.size, P.shape[0]
        out = np.full(L, -1, np.int64)
        R = self.residual(lost, P, X, linked, cfg.rigid_min_frames, cfg.rigid_std_mm, 1)
        # a track lost in the take's first frames has no learned group yet: it is found by the distances
        # of those frames, to two partners at least (one fixes only a sphere); a track that started later
        # and was lost before it learned a group is a new id again (its partners may be new ids too)
        early = first & ~(self.n[lost] >= cfg.rigid_min_frames).any(axis=1)
        if early.any():
            R[early] = self.residual(lost[early], P, X, linked, EARLY_FRAMES, cfg.rigid_std_mm, FIND_PARTNERS)
        blind = np.flatnonzero(~np.isfinite(R).any(axis=1))
        if blind.size:
            R[blind] = self.stand_ins(lost[blind], P, X, linked, cfg.rigid_min_frames, cfg.rigid_std_mm)
        gate = np.minimum(cfg.max_speed_mm_per_frame * (missing + 1.0), _RELINK_MAX_MM)
        R[np.linalg.norm(P[None, :, :] - last_X[:, None, :], axis=2) > gate[:, None]] = np.nan
        fits = R <= cfg.rigid_tolerance_mm
        if not fits.any():
            return out, 0
        C = np.where(np.isnan(R), np.inf, R)
        i = np.argmin(C, axis=1)
        best = C[np.arange(L), i]
        C2 = C.copy()
        C2[np.arange(L), i] = np.inf
        clear_row = C2.min(axis=1) > 2.0 * best + CLEAR_MARGIN_MM
        j = np.argmin(C, axis=0)
        bestc = C[j, np.arange(Q)]
        Cc = C.copy()
        Cc[j, np.arange(Q)] = np.inf
        clear_col = Cc.min(axis=0) > 2.0 * bestc + CLEAR_MARGIN_MM
        ok = fits[np.arange(L), i] & (j[i] == np.arange(L)) & clear_row & clear_col[i]
        out[ok] = i[ok]
        return out, int(np.count_nonzero(fits.any(axis=1) & ~ok))


def _lever(mean: np.ndarray) -> np.ndarray:
    """Pair distances mm -> the share of a distance error each pair is judged by: 1 up to ``_LEVER_MM``,
    then in proportion.  A joint's small rotation between two segments changes their markers'
    distance in proportion to the lever arm: markers far apart look rigid over the first second of a
    take (or of an exercise) and then drift by a few mm, which must not outvote the near partners that
    tell a marker from its cluster neighbour."""
    with np.errstate(invalid="ignore"):
        return np.maximum(1.0, mean / _LEVER_MM)


def vote_displacements(P0: np.ndarray, P: np.ndarray, movers: np.ndarray, moves: np.ndarray, cfg: TrackerConfig
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Tracks seen once, at (L, 3) mm, and this frame's (Q, 3) new points; (K, 3) positions and (K, 3)
    displacements of the tracks measured in both frames -> (L,) the point each track moved to (-1: not
    decided), (L,) bool ended as ambiguous.

    Each candidate point within the enlarged region (``search_3d_mm`` x ``search_scale``) gives a
    displacement; it is supported by every neighbour of its cluster (within ``_CLUSTER_MM``: other new
    tracks by a candidate of theirs, measured tracks by their motion) that moves the same way within
    ``_VOTE_TOL_MM``: a cluster moves together.  The best supported candidate, when clearly so, wins;
    with several candidates and no clear one the track is ended (a new id, not a guess)."""
    L = P0.shape[0]
    choice = np.full(L, -1, np.int64)
    drop = np.zeros(L, bool)
    if P.shape[0] == 0 or L == 0:
        return choice, drop
    d = np.linalg.norm(P0[:, None, :] - P[None, :, :], axis=2)
    er, eq = np.nonzero(d <= cfg.search_3d_mm * cfg.search_scale)
    if er.size == 0:
        return choice, drop
    disp = P[eq] - P0[er]
    # a cluster turns while it moves: its markers' displacements differ by a share of their length
    tol = _VOTE_TOL_MM + _VOTE_TOL_SHARE * np.linalg.norm(disp, axis=1)[:, None]
    # (the voters are the track's cluster: a limb further away may move the other way, e.g. the other foot)
    reach = min(cfg.correlation_radius_mm, _CLUSTER_MM)
    near = np.linalg.norm(P0[:, None, :] - P0[None, :, :], axis=2) <= reach
    same = (np.linalg.norm(disp[:, None, :] - disp[None, :, :], axis=2) <= tol) & near[er][:, er]
    same &= er[:, None] != er[None, :]
    by_row = np.zeros((er.size, L), bool)
    a, b = np.nonzero(same)
    by_row[a, er[b]] = True
    support = by_row.sum(axis=1).astype(np.float64)
    if movers.shape[0]:
        ok = np.linalg.norm(disp[:, None, :] - moves[None, :, :], axis=2) <= tol
        ok &= np.linalg.norm(P0[er][:, None, :] - movers[None, :, :], axis=2) <= reach
        support += ok.sum(axis=1)
    n_cand = np.bincount(er, minlength=L)
    order = np.lexsort((-support, er))
    start = np.searchsorted(er[order], np.arange(L))
    has = n_cand > 0
    first = np.where(has, order[np.minimum(start, er.size - 1)], 0)
    best = np.where(has, support[first], 0.0)
    second = np.full(L, -1.0)
    two = n_cand > 1
    second[two] = support[order[start[two] + 1]]
    clear = has & (best >= 1) & (best > second)
    choice[clear] = eq[first[clear]]
    drop = two & ~clear
    return choice, drop


def unambiguous(a: np.ndarray, missing: np.ndarray, free: np.ndarray, pred: np.ndarray, Xn: np.ndarray) -> np.ndarray:
    """(U,) the point (into ``free``) each unlinked track took (-1 none), (U,) their frames missing,
    (U, 3) predictions mm, ``Xn`` the new points -> ``a`` without the re-links after a gap that
    another of these tracks expects almost as well (``_AMBIGUITY_RATIO``): a fragment (a new id) is
    better than an identity switch."""
    gap = np.flatnonzero((a >= 0) & (missing > 0))
    if gap.size == 0 or a.size < 2:
        return a
    P = Xn[free[a[gap]]]
    D = np.linalg.norm(P[:, None, :] - pred[None, :, :], axis=2)
    mine = D[np.arange(gap.size), gap].copy()
    D[np.arange(gap.size), gap] = np.inf
    amb = D.min(axis=1) < _AMBIGUITY_RATIO * mine
    out = a.copy()
    out[gap[amb]] = -1
    return out


def identity_report(tracker: Any, labels: Callable[[np.ndarray], tuple[str, ...]]) -> dict[str, Any]:
    """report.json's identity figures of a Tracker: per label the re-links (found again after a gap),
    bridged frames (interpolated across a glitch or a gap within the decision lag) and glitches
    stepped over; totals, and the re-links refused as ambiguous (each gave a new id: a fragment)."""
    stats = tracker.identity_stats()
    ids = np.array(sorted(stats), np.int64)
    names = labels(ids) if ids.size else ()
    per = {name: stats[int(i)] for name, i in zip(names, ids.tolist())}
    return {"relinks": sum(v["relinks"] for v in per.values()), "bridged": sum(v["bridged"] for v in per.values()),
            "glitches": sum(v["glitches"] for v in per.values()), "relinks_refused": int(tracker.refused),
            "new_ids_after_start": int(tracker.births_after_start), "per_marker": per}
