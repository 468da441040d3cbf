"""Metrics, evaluation runs (DeMoN samples, synthetic scenes, workspaces against GT), the HTML report
and renders.
"""
