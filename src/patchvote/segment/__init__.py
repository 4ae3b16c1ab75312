"""Segmentation: where each object is in the image (Mask R-CNN, ground-truth masks, external
detections), and the object clouds cut out of the depth image under those masks."""
