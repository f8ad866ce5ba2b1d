"""startrack_model: the STAR-Track torch model, its eager graphs, checkpoints and training.

Dimension letters in shape comments: V cameras, Q detection queries, T tracks, N = Q + T decoder queries,
C channels, L FPN levels, K classes, D decoder layers, H/W image height/width.
"""
