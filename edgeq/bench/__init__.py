"""``edgeq bench``: full decision steps (heightmap in, action out) timed per backend."""
