"""A bare Zenoh queryable that answers ``{"ok": true}``: the baseline of ``bench_latency``.

Usage: ``child_ping.py LISTEN KEY``; prints ``ready`` once declared, serves until stdin closes.
"""

import sys

from piezo_hil.service.zenoh_session import open_session


def main(listen: str, key: str) -> None:
    session = open_session(listen=[listen])

    def on_query(q) -> None:
        q.reply(q.key_expr, b'{"ok": true}')
        q.drop()

    queryable = session.declare_queryable(key, on_query)
    print("ready", flush=True)
    sys.stdin.read()
    queryable.undeclare()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
