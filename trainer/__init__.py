"""Training of goal metrics (DPN and the baselines) into the model repository."""
