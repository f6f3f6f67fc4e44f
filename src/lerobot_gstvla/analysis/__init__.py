"""What a trained checkpoint does: DA-CoT accuracy and latency, the paper's attention analysis, the figures and the table printer."""
