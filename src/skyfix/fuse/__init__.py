"""Multi-site fusion: time sync, association, N-view triangulation, smoothing.

Entry point for a run folder: :func:`fuse_run`. The pure pipeline over ray tracks is
:func:`fuse_tracks`; see ``docs/fuse.md`` for the method.
"""

from skyfix.fuse.config import FuseConfig
from skyfix.fuse.core import FusedTrack, FuseResult, fuse_tracks, triangulate_robust
from skyfix.fuse.run import fuse_run, load_site_tracks, trajectory_table
from skyfix.fuse.tracks import RayTrack, tracks_from_table

__all__ = ["FuseConfig", "FusedTrack", "FuseResult", "fuse_tracks", "triangulate_robust",
           "fuse_run", "load_site_tracks", "trajectory_table", "RayTrack", "tracks_from_table"]
