"""Capture synthesis: motion clips, the skinned body, clothing, the camera rig, noise and rendering."""
