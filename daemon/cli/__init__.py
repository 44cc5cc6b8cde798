"""The command lines: ``mocapd`` (:mod:`.main`, one module per subcommand) and ``mocapctl`` (:mod:`.mocapctl`)."""
