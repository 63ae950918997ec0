"""The worker processes of the bench scripts, one module a side; each runs as a script
(``python bench/workers/<bench>_<side>.py --data DIR/data.json``) under the project's venv or a
peer's, and answers its parent as :class:`peers.Worker` expects."""
