"""What a run gives its users: the IMC2023/2024 submission CSV, the ``--model-out`` folder (models, PLY,
pictures, the HTML viewer), pictures of matches and cameras, and hloc's feature and match files."""
