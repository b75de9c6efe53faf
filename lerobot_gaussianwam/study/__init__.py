"""The CPU study: its stages (record .. closed loop), the representation probes, open-loop action error and the report."""
