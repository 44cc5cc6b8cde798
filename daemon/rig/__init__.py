"""The camera rig: the DLT (:mod:`.dlt`), the camera model (:mod:`.cameras`: DLT ↔ 3×4 camera matrix ↔ K, R, t, the
OpenCV form, projection and undistortion) and the calibration file (:mod:`.calfile`, docs/calibration.md).

Lengths are millimetres and image coordinates pixels throughout (DESIGN.md, "Conventions")."""
