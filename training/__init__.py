"""Training: the learned encoders (frames from sequences, augmentation, metric losses, the loop) and the pose
regressor (`apr`), validated through `lidarplace.evaluation`."""
