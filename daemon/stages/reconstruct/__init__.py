"""3-D reconstruction from synchronised 2-D centroids: :mod:`.triangulate` (batched N-camera DLT triangulation and its
maximum-likelihood refinement) and :mod:`.correspond` (which centroids of which cameras are one marker)."""
