"""cagecap.acquire: capture -- camera backends, capture workers, the software trigger, recording
and dropped-frame accounting.  Importing this package imports no camera SDK.

The rig file, camera model, session folder and wire it uses live in cagecap.core; the detector it
runs per frame in cagecap.detect.  Not here: reconstruction (cagecap.track), the synthetic cage
(cagecap.synth, plugged in as the ``synthetic`` backend), the server (cagecap.server).
"""

from cagecap.acquire.backends import CameraSource, Capabilities, CapturedFrame, MemorySource, make_source, open_source

__all__ = ["CameraSource", "Capabilities", "CapturedFrame", "MemorySource", "make_source", "open_source"]
