"""``python -m craft_cli`` = ``craft``."""

from craft_cli.app import main

main()
