"""What the experiment recipes (``passive``, ``active``, ``shadow``) share: the resumable
stage runner (``stages.py``) and the PreCo-training stage (``preco_stage.py``). The recipes
import this layer and the library below it, never each other; ``tests/test_architecture.py``
holds them to that."""
