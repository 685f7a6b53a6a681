"""torchtrack: markerless multi-view human motion capture stabilised by retrieved motion priors.

Re-implements Baak, Rosenhahn, Müller, Seidel, "Stabilizing Motion Tracking Using Retrieved Motion Priors"
(ICCV 2009) in PyTorch. Units: metres and radians inside, millimetres in reports; world z is up, ground z = 0.
"""

__version__ = "0.1.0"
