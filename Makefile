# The two commands of README.md. Both set up .venv/ on first use (scripts/setup.sh is idempotent).
.PHONY: setup demo test

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/slpr demo

test: setup
	.venv/bin/python -m pytest
