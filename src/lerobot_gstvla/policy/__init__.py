"""The LeRobot policy: GSTVLAConfig, GSTVLAPolicy and the processors, by LeRobot's file convention; the model card."""
