"""`python -m tcrl_jax.train key=value ...`: the command-line entry point.

It maps `key=value` overrides onto the typed configuration (tcrl_jax.config),
validates them before anything is built, and prints the resolved configuration.
The pipeline stages (source PPO, randomization, TCRL training, transfer
evaluation, report) attach here as they are built.
"""

from __future__ import annotations

import sys
from typing import Sequence

from tcrl_jax import config as config_lib

USAGE = """usage: python -m tcrl_jax.train [key=value ...]

  env=NAME          robot: {robots}
  preset=NAME       named preset: {presets}
  seed=N            PRNG seed
  SECTION.FIELD=V   any field; allowed keys:
{keys}
"""


def usage() -> str:
    from tcrl_jax.envs import registry

    keys = "\n".join(f"                      {k}" for k in config_lib.allowed_keys())
    return USAGE.format(robots=", ".join(sorted(registry.ROBOTS)),
                        presets=", ".join(sorted(config_lib.PRESETS)), keys=keys)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(usage())
        return 0
    try:
        config = config_lib.parse_overrides(argv)
    except config_lib.ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        print("run `python -m tcrl_jax.train --help` for the allowed keys", file=sys.stderr)
        return 2
    print("# resolved configuration")
    print(config_lib.format_config(config))
    print("# no training stage is implemented yet: this build validates and prints the "
          "configuration only")
    return 0


if __name__ == "__main__":
    sys.exit(main())
