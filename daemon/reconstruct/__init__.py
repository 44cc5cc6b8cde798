"""3-D reconstruction from synchronised 2-D centroids: :mod:`.triangulate` (batched N-camera DLT triangulation and its
maximum-likelihood refinement)."""
