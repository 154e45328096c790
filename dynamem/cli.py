"""``dynamem <verb>`` — filled in below."""
def main(argv=None):
    raise SystemExit("not yet")
