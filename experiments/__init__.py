"""What evaluate.py runs: Table I, Table II and the proposal sweep over members' proposal files
(experiments/README.md)."""
