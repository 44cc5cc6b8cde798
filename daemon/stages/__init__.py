"""The frame path as stages, data in and data out: :mod:`.detect` (frame → centroids), :mod:`.assemble` (centroids →
frame sets), :mod:`.reconstruct` (frame set → 3-D points), :mod:`.identify` (3-D points → labelled markers),
:mod:`.model` (labelled markers → segment poses and joint angles) and :mod:`.process` (all of them after assembly)."""
