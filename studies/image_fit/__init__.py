"""The image-fitting study: ``variants``, ``study`` (the fits) and ``report``."""
