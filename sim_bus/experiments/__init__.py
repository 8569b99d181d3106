"""Offline experiments of the paper, run on the simulated arm without the wire."""
