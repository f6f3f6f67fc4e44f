"""The data tools: LeRobot's depth layout, intrinsics, depth-to-colour alignment, RGB-D scenes, the episode writer, camera poses and the DA-CoT annotator."""
