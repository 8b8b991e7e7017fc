"""Camera node agent: capture, per-frame timestamps, segments, disk budget, upload.

Modules
-------
config     node.toml dataclasses, loaded and validated in one place
sources    camera sources behind one interface (picamera2, OpenCV, file, synthetic)
timing     fit of frame time against frame number / sensor time (lower envelope)
clock      clock synchronization state (chrony, timedatectl)
segment    atomic segment writer (video + frames.csv + JSON), spool directory
disk       disk budget (oldest uploaded first; stop or overwrite oldest when full)
uploader   store-and-forward, chunked, resumable, SHA-256 verified HTTP(S) upload
health     heartbeat payload (disk, CPU temperature, clock, queue)
agent      the running agent (capture thread + upload thread)
"""

from skyfix.node.config import NodeConfig, load_node_config

__all__ = ["NodeConfig", "load_node_config"]
