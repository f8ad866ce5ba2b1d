"""startrack runtime: scenes, evaluation, preprocessing and the tracker loop over ONNX graphs; never imports torch.

Dimension letters used in shape comments across the project:
V cameras, Q detection queries, T tracks, N = Q + T decoder queries, C channels, L FPN levels,
K classes, H/W image height/width, B box code size (10).
"""
