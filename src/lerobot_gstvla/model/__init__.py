"""The GST-VLA method in plain PyTorch, transformers and peft: encoders, GST, rendering, reasoning, the action expert; nothing of LeRobot."""
