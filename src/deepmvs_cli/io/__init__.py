"""File formats: COLMAP models, depth-map files, PLY, views.json, exports and pose imports."""
