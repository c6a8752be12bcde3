"""The subcommands. Each module has `HELP`, `add_arguments(parser)` and `run(args) -> int`.

Modules must not import torch (or anything heavy) at import time: `arpctl --help` stays fast.
"""

COMMANDS = {
    "collect": "arpctl.commands.collect",
    "convert": "arpctl.commands.convert",
    "info": "arpctl.commands.info",
    "train": "arpctl.commands.train",
    "eval": "arpctl.commands.eval",
    "ablate": "arpctl.commands.ablate",
    "demo": "arpctl.commands.demo",
}
