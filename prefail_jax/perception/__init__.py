"""Perception, on the simulator and the labels: cameras (``camera``), contours from projections and
masks (``contour``), the two-camera renderer (``render``), jitted 2D ICP (``icp``), relative motion and
pose of object and carrier (``relative_motion``) and the features of whole datasets (``features``)."""
