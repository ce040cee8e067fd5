"""The DoubleTake network (torch, training only), losses, training, ONNX export and quantisation,
and the shipped ONNX files with their manifest. Nothing here yet: see issue 4."""
