"""The evaluator: labels grasp candidates from their metrics."""
