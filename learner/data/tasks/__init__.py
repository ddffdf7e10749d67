"""One module a task: see the task registry, ``common/tasks.py``."""
