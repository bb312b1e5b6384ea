"""The facegen command line: thin click commands over the library, one module per group.

info (facegen info), data (data ict / import), train (train shape / export), run (sample, edit,
validate, report), evaluate (eval recon / samples / ablation), texture (the texture side's
commands in data, train and eval, and the texture group); common holds the error mapping.

Exit codes: 0 success, 1 some batch items failed, 2 bad input, 3 missing input (kit, model,
file), 4 output could not be written. Errors print one line naming the file and the key.
Every library import is inside a command, so `facegen --help` does not import torch.
"""

from __future__ import annotations

import click

from . import data, evaluate, info, run, studio, texture, train


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="facegen")
def main():
    """facegen: batch generator of 3D face assets on the ICT-FaceKit template.

    \b
    Examples:
      facegen info                                   the template, its parts, installed models
      facegen data ict --count 1000 --seed 0 --out data/ict1000
      facegen data import scans/ --out data/studio   your own registered scans
      facegen sample --count 10 --out out/heads      textured random heads (OBJ + glTF)
      facegen edit recipes/nose-and-lips.yaml        a recipe's vertex drags (docs/editing.md)
    """


for command in (info.info, data.data, train.train, run.sample, run.edit, run.validate, run.report,
                evaluate.evaluate, studio.studio):
    main.add_command(command)
texture.register(main)
