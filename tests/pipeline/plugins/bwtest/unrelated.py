"""Imported by nothing: editing this file must leave every stage cached."""

UNUSED = 1
