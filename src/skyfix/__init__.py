"""skyfix: 3D aircraft positions from ground-based, time-synchronized fish-eye cameras.

Stages live in their own modules/packages: ``camera`` (lens models and orientation),
``frames`` (WGS84/ECEF/ENU/runway geodesy), ``triangulate`` (N-view intersection),
``survey`` (survey format v1), ``trajectory`` (the shared output table), ``simulate``,
``detect``, ``identify``, ``fuse``, ``adsb``, ``compare``, ``report``, ``calibrate``,
``node``, ``server``, ``noise``. ``skyfix.cli`` is a thin layer over these.
"""

__version__ = "0.1.0"
