"""Rover view planning: candidates, vectorized scoring, greedy NBV, tours -> plans."""
