"""Dense depth: the sweep, infer and refine stages per view, range rules, the memory guard, the pose
check, the consistency pass, status and Ray.
"""
