"""bodycap-client: talk to a bodycap server without importing any of it.

``Client`` / ``AsyncClient``: REST helpers and live frames over WebSocket (with the credit
acknowledgement protocol); ``zenoh_frames``: frames straight from zenoh; ``Frame``: a typed
frame with numpy orientations.
"""

from bodycap_client.client import AsyncClient, Client
from bodycap_client.errors import BodycapError
from bodycap_client.frames import Frame, JointAngles, SegmentPose
from bodycap_client.zenoh_frames import zenoh_frames

__all__ = ["AsyncClient", "BodycapError", "Client", "Frame", "JointAngles", "SegmentPose", "zenoh_frames"]
