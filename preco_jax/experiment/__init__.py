"""What the experiment recipes (``passive``, ``active``, ``shadow``) share: the resumable
stage runner (``stages.py``). The recipes import this layer and the library below it, never
each other; ``tests/test_architecture.py`` holds them to that."""
