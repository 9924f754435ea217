"""A bare Python + Zenoh process that declares a liveliness token: the baseline of ``bench_startup``.

Usage: ``child_token.py LISTEN CONNECT KEY``; holds the token until stdin closes.
"""

import sys

from piezo_hil.service.zenoh_session import open_session


def main(listen: str, connect: str, key: str) -> None:
    session = open_session(listen=[listen], connect=[connect])
    token = session.liveliness().declare_token(key)
    sys.stdin.read()
    token.undeclare()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3])
