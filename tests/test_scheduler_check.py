"""``maghand estimate --scheduler``: an address that is not a Dask scheduler is refused with a message (distributed's
Client would wait forever on a server that accepts and never answers), a real scheduler is accepted."""

import socket
import threading

import pytest

from maghand.cli.estimate import check_scheduler
from maghand.errors import MaghandError


@pytest.fixture()
def silent_server():
    """A TCP server that accepts connections and never says a word (a web server waiting for a request)."""
    server = socket.create_server(("127.0.0.1", 0))
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        server.settimeout(0.1)
        while not stop.is_set():
            try:
                held.append(server.accept()[0])
            except TimeoutError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield f"tcp://127.0.0.1:{server.getsockname()[1]}"
    stop.set()
    thread.join()
    for conn in held:
        conn.close()
    server.close()


def test_a_server_that_never_answers_is_refused_within_the_deadline(silent_server):
    with pytest.raises(MaghandError, match="no Dask scheduler answered within 0.5 s"):
        check_scheduler(silent_server, timeout_s=0.5)


def test_an_address_distributed_cannot_parse_is_refused():
    with pytest.raises(MaghandError, match="not a scheduler address"):
        check_scheduler("nonsense", timeout_s=0.5)


def test_a_dask_scheduler_is_accepted():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=None) as cluster:
        check_scheduler(cluster.scheduler_address, timeout_s=10)
