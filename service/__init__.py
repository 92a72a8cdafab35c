"""The reward-metric service: HTTP and Zenoh front ends over the model repository."""
