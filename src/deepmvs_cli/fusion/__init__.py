"""Depth maps -> one point cloud (own backend with its checks, cache, normals and streamed PLY; the
COLMAP backend) and meshes.
"""
