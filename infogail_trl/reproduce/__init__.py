"""The reproduction behind ``infogail-reproduce`` (:mod:`infogail_trl.cli.reproduce`).

:mod:`~infogail_trl.reproduce.plan`: which runs, with which configs and stages;
:mod:`~infogail_trl.reproduce.training`: training them, one process per run (file locks), in
stages; :mod:`~infogail_trl.reproduce.tables`: the measured tables (Table 1, behaviour, Table 2's
expert, settings, wall times); :mod:`~infogail_trl.reproduce.figures`: the page's figures;
:mod:`~infogail_trl.reproduce.page`: the sections of ``results.md``;
:mod:`~infogail_trl.reproduce.log`: the progress log.
"""
