"""Ingest: a video or an image folder -> a posed dataset (``frames``: which frames, ``sfm``: pycolmap,
``ingest``: normalisation and the dataset on disk)."""
