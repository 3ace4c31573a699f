"""Ready-made scenes: recipes that call the builder (the drawdown test and its packing helpers)."""

from .batch import BatchWorldResult, DrawdownBatch, build_drawdown_batch, drawdown_runner
from .drawdown import (
    Drawdown,
    DrawdownConfig,
    RunInfo,
    add_drawdown_walls,
    build_drawdown,
    drawdown_faces,
    drawdown_walls,
    law_to_dict,
)
from .packing import (
    default_cache_dir,
    load_packing,
    packing_key,
    random_sequential_insertion,
    sample_power_law_diameters,
    save_packing,
)

__all__ = ["BatchWorldResult", "DrawdownBatch", "build_drawdown_batch", "drawdown_runner",
           "Drawdown", "DrawdownConfig", "RunInfo", "add_drawdown_walls", "build_drawdown", "default_cache_dir",
           "drawdown_faces", "drawdown_walls",
           "law_to_dict", "load_packing", "packing_key", "random_sequential_insertion",
           "sample_power_law_diameters", "save_packing"]
