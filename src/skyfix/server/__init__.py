"""Collection server (the ``server`` extra: FastAPI + uvicorn), see docs/server.md.

Modules
-------
catalogue  SQLite (default, WAL) or PostgreSQL catalogue: tokens, segments, heartbeats,
           calibrations; gaps
storage    the data folder: incoming uploads, finished segments, atomic moves
auth       token hashing and the FastAPI dependencies (site, reader, admin)
api        the JSON API router (uploads, heartbeats, calibration, listings)
app        ``create_app(data_dir, ...)``: builds the FastAPI app from routers
export     ``export_survey``: catalogue + files -> a survey (survey format v1)

Only ``app``, ``api`` and ``auth`` import FastAPI; ``catalogue``, ``storage`` and ``export``
work with the standard library and skyfix alone.
"""
