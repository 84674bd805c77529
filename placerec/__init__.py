"""placerec: where is the robot, from one omnidirectional image.

The library is a stack of layers, each importing only those below it (docs/ARCHITECTURE.md):
:mod:`placerec.core`, :mod:`placerec.data`, :mod:`placerec.models`, :mod:`placerec.synth`,
:mod:`placerec.index`, :mod:`placerec.inference`, :mod:`placerec.training`,
:mod:`placerec.evaluation`, :mod:`placerec.tracking`, :mod:`placerec.sensors`,
:mod:`placerec.odometry` and :mod:`placerec.apps`; :mod:`placerec.cli` is the command line. A script
starts at :mod:`placerec.apps.targets` (open, build, add to and evaluate any target).
"""

__version__ = "0.1.0"
