"""Layer 9, the other sensors: UWB ranges, 60 GHz RSSI and LiDAR, alone or fused with the camera.
Reading them (:mod:`~placerec.sensors.data`), training their models (:mod:`~placerec.sensors.training`)
and answering through the same :class:`~placerec.inference.localizer.Localizer` interface as images
(:mod:`~placerec.sensors.query`); LiDAR range images matched over every azimuth shift, a turn-proof match
that learns nothing (:mod:`~placerec.sensors.scan`); camera images matched to the training images at the
index's yaw turns, likewise (:mod:`~placerec.sensors.match`).

May import: the layers below it (core ... tracking).
"""
