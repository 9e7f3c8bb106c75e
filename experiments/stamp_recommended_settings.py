"""Write a recipe's recommended test-time settings into a model it made, as `lptpipe train --recipe` does for the
models it finishes (lptpipe/training/recipe.py finish_model): for the shipped model, trained before its recipe had a
[recommended] table, and for any model after the table changes, without training again.

The recipe is the one source of the settings; the file is rewritten in place with its tensors and other metadata
unchanged (lptpipe.model.checkpoint.write_recommended_settings), the same bytes however often it runs. The sha256
changes with the settings: run benchmarks/record_shipped_metrics.py afterwards for the shipped model.

    python experiments/stamp_recommended_settings.py [--recipe efficientlpt-lite-shipped]
        [--checkpoint lptpipe/assets/efficientlpt-lite.safetensors]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lptpipe.inference.model_backend import DEFAULT_CHECKPOINT
from lptpipe.model.checkpoint import read_recommended_settings
from lptpipe.training.checkpointing import sha256
from lptpipe.training.recipe import finish_model, load_recipe, recipe_path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default="efficientlpt-lite-shipped", help="a recipe's name or .toml path")
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT, help="the model, rewritten in place")
    args = parser.parse_args()
    recipe = load_recipe(recipe_path(args.recipe))
    if not recipe.recommended:
        raise SystemExit(f"{recipe.source}: recommends no settings ([recommended] settings); nothing to write")
    finish_model(recipe, args.checkpoint, args.checkpoint)
    stamped = read_recommended_settings(args.checkpoint)
    assert stamped is not None and stamped.settings == recipe.recommended
    print(f"{args.checkpoint}: recommends {', '.join(stamped.settings)} (chosen on {stamped.chosen_on}); "
          f"sha256 {sha256(args.checkpoint)}")


if __name__ == "__main__":
    main()
