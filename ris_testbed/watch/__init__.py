"""The live view (`ris-testbed watch`)."""
