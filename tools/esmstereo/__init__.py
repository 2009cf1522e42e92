"""Python reference tooling for the ESMStereo C++ engine."""

from .model import (ESMStereo, VARIANTS, build_model, infer_variant_from_keys,  # noqa: F401
                    strip_module_prefix)
