"""Evaluation programs: sampling, demonstration generation, sweeps."""
