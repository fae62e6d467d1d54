"""What model-aided tracking gives per frame and counts per run (aided.py): the sources of a marker's
position, the fit's status, the frame's result and the run's counters.

Not here: the per-frame flow itself (aided.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SRC_MISSING = 0      # no position
SRC_TRACKED = 1      # a tracker point (its id bound to this marker)
SRC_MONOCULAR = 2    # one camera's ray intersected with the model sphere
SRC_ESTIMATED = 3    # the fitted skeleton's estimate (no measurement)

FIT_NONE = 0         # no pose: the actor not found yet, or lost and not recovered this frame
FIT_OK = 1           # fitted from the previous frame's pose
FIT_REINIT = 2       # lost or unknown, re-initialised from labelled markers this frame
FIT_START = 3        # found by the start search this frame
FIT_TIMEOUT = 4      # the frame's deadline passed before its fit: published without a pose


@dataclass(frozen=True)
class AidedFrame:
    """Model-order result of one frame: X (M, 3) mm (NaN = missing), source (M,) SRC_*, flags (M,)
    uint8, track_id (M,) the tracker id bound to each marker (-1 none), pose (P,) (NaN = no pose),
    joints (J, 3) mm (NaN = no pose), fit_rms_mm of the skeleton fit, status FIT_*."""

    X: np.ndarray
    source: np.ndarray
    flags: np.ndarray
    track_id: np.ndarray
    pose: np.ndarray
    joints: np.ndarray
    fit_rms_mm: float
    mono_camera: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (M,) camera or -1
    status: int = FIT_OK

    @property
    def measured(self) -> np.ndarray:
        return (self.source == SRC_TRACKED) | (self.source == SRC_MONOCULAR)

    @property
    def fitted(self) -> bool:
        return self.status in (FIT_OK, FIT_REINIT, FIT_START)


# Counters, one field each (the same shape as the counters of rigid_track.RigidCounts: duplicates pairs them)
@dataclass
class FitCounts:
    """Per-run counters: frames fitted, lost (a fit beyond its bounds), re-initialisations from
    labels, starts found by the search, frames past their deadline, frames without a pose, subtree
    searches of the per-limb check and the limbs they moved to a better pose."""

    fitted: int = 0
    lost: int = 0
    reinitialised: int = 0
    started: int = 0
    timeouts: int = 0
    no_pose: int = 0
    limb_searches: int = 0
    limb_relocations: int = 0
    label_swaps: int = 0
