"""Running the numpy or Python form of a rule that an optional C extension also implements."""


def reference_form(module, extension: str, function, *args, **kwargs):
    """``function(*args, **kwargs)`` with ``module.<extension>`` set to None, so that it takes the numpy
    or Python form (the reference the compiled one must equal); the extension is put back afterwards."""
    saved = getattr(module, extension)
    setattr(module, extension, None)
    try:
        return function(*args, **kwargs)
    finally:
        setattr(module, extension, saved)
