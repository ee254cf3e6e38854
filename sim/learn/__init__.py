"""Learning in the twin: rendered segmentation datasets, the CNN's training and its ONNX export."""
