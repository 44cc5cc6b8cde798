"""Camera calibration: the DLT and its camera model, the calibration file, importers and the ``calibrate`` command.

- :mod:`.dlt`: the 11-parameter direct linear transformation from control points (Abdel-Aziz & Karara 1971), in its
  classic (L12 = 1 least squares) and normalised (homogeneous SVD) forms, and the lens-term extension of Marzan &
  Karara (1975);
- :mod:`.cameras`: the camera model: DLT ↔ 3×4 camera matrix ↔ K, R, t, the OpenCV form, projection and undistortion;
- :mod:`.calfile`: the calibration TOML file (``docs/calibration.md``);
- :mod:`.importers`: DLT coefficient files (DLTdv, vaila), Qualisys QTM ``.qca`` exports, caliscope/anipose TOML;
- :mod:`.command`: ``mocapd calibrate``.

Lengths are millimetres and image coordinates pixels throughout (DESIGN.md, "Conventions").
"""
