"""Datasets: posed images behind one interface (``datasets``), image files (``images``), and the project's own
synthetic video with exact cameras (``synthetic``)."""
