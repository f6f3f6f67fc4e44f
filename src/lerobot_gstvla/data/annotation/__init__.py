"""DA-CoT targets from recorded episodes: object masks or the simulator's state -> the four thoughts in the camera frame."""
