"""Imported by `echo`: editing this file must change echo's code version."""


def describe(value: int) -> dict:
    return {"value": value, "square": value * value}
