"""Structure from motion (pycolmap, its log) and neighbour / range selection (views.json)."""
