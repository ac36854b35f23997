"""The dynamic-scene study: ``records`` (the result files), ``tables``, ``figures``, ``report``."""
