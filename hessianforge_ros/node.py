import argparse
def main(argv=None):
    argparse.ArgumentParser(prog="mapper").parse_args(argv)
