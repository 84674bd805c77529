"""Layer 10, LiDAR odometry: a CNN on consecutive range images, a 2-D ICP baseline, and the motion
they give the tracker.

May import: the layers below it (core ... sensors).
"""
