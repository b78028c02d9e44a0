"""Monocular visual odometry. So far: the document's camera pre-processing (grey, downsampling)."""
