"""Cost aggregation (guided filter, SGM) and the DenseCRF + sub-plane refinement."""
