"""Calibrating a rig: wand calibration (:mod:`.wand`, :mod:`.extrinsics`, :mod:`.bundle`, :mod:`.ground`,
:mod:`.wandcal`, :mod:`.report`), intrinsics from a ChArUco board (:mod:`.charuco`), and other tools' calibration files
(:mod:`.importers`: DLT coefficient files, Qualisys ``.qca``, caliscope/anipose TOML). The camera model and the
calibration file are :mod:`mocapd.daemon.rig`; the ``mocapd calibrate`` commands are :mod:`mocapd.daemon.cli.calibrate`.
"""
