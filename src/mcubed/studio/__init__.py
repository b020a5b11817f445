"""Step 0 of the method: from calibrated, synchronised cameras to voxel volumes."""

from .cameras import Camera, read_cameras_json, ring_cameras, write_cameras_json

__all__ = ["Camera", "read_cameras_json", "ring_cameras", "write_cameras_json"]
