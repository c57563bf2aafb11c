"""Offline tools: paper reproduction, benchmarks, recording plots."""
