"""The console commands (gstvla-record, gstvla-demo, ...): one module per command, thin over the rooms below."""
