"""``python -m craft_cli`` = ``craft``."""

from craft_cli.app import main

if __name__ == "__main__":  # not when a spawned worker process imports it
    main()
