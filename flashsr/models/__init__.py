"""Models: the registry (``create_model``, ``list_models``), flashsr checkpoints (``load_model``, ``save_weights``,
``read_meta``) and official-checkpoint loading (``load_official``)."""
from flashsr.models.official import load_official
from flashsr.models.factory import create_model, load_model, read_meta, save_weights
from flashsr.models.registry import is_learned, list_models, register_model

__all__ = ["create_model", "is_learned", "list_models", "load_model", "load_official", "read_meta", "register_model",
           "save_weights"]
