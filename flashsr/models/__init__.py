"""Models: registry (``create_model``, ``list_models``) and official-checkpoint loading (``load_official``)."""
from flashsr.models.official import load_official
from flashsr.models.registry import create_model, is_learned, list_models, register_model

__all__ = ["create_model", "is_learned", "list_models", "load_official", "register_model"]
