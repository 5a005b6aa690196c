"""The commands of the ``craft`` app (``craft_cli.app`` registers them).

    stages   collect, convert, pretrain, train, eval
    run      craft run (a recipe), craft report
    utility  craft cache ls / verify / gc, tasks, score
    export   craft export lerobot, craft export policy
    common   what the commands share: options, the cache they open, artifacts by key prefix
"""
