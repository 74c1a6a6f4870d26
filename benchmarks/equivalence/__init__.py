"""Equivalence checks on finished runs: batched, compacted and shared evaluations give the same worlds as the plain path."""
