"""The DA-CoT record: its vector layout and text, parsing and accuracy, and the run-time confidence of a generated chain."""
