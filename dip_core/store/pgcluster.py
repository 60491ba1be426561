"""A throwaway local PostgreSQL cluster, for the store's tests and benchmark.

:func:`start_cluster` runs ``initdb`` in a new temporary folder, starts the server on a free
port of 127.0.0.1 (its unix socket in that folder too) and returns a :class:`LocalCluster`,
which creates and drops databases and stops the server (removing the folder) at the end. It
needs the PostgreSQL server binaries (Debian: ``apt-get install -y postgresql``, found under
``/usr/lib/postgresql/<version>/bin``, or set ``DIP_RL_PG_BIN``); ``initdb`` refuses to run as
root, so as root the server runs as the ``postgres`` user the Debian package creates.
"""

from __future__ import annotations

import atexit
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path
from typing import Any

BIN_GLOB = "/usr/lib/postgresql/*/bin"
SERVER_USER = "postgres"
INSTALL_HINT = (
    "install the PostgreSQL server (bash .ci/install_postgresql.sh, or apt-get install -y "
    "postgresql) or set DIP_RL_PG_BIN to the folder holding initdb and pg_ctl"
)
FAST_SETTINGS = ("fsync=off", "synchronous_commit=off", "full_page_writes=off")
"""Settings of a cluster whose data need not survive a crash of the machine (tests): a killed
client still loses nothing the server acknowledged."""


class ClusterError(RuntimeError):
    """The local cluster could not be started; the message says what to install or fix."""


def find_bin_dir() -> Path:
    """The folder holding ``initdb`` and ``pg_ctl`` (the newest installed version)."""
    env = os.environ.get("DIP_RL_PG_BIN")
    candidates = [Path(env)] if env else []

    def version(path: Path) -> tuple[int, ...]:
        text = path.parent.name
        return tuple(int(p) for p in text.split(".") if p.isdigit())

    candidates += sorted(Path("/").glob(BIN_GLOB.lstrip("/")), key=version, reverse=True)
    on_path = shutil.which("initdb")
    if on_path:
        candidates.append(Path(on_path).parent)
    for folder in candidates:
        if (folder / "initdb").is_file() and (folder / "pg_ctl").is_file():
            return folder
    raise ClusterError(
        f"PostgreSQL server binaries (initdb, pg_ctl) not found (looked in "
        f"{[str(c) for c in candidates] or BIN_GLOB}); {INSTALL_HINT}"
    )


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on (just now)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class LocalCluster:
    """A running throwaway cluster: :meth:`url`, :meth:`create_database`, :meth:`stop`."""

    def __init__(self, root: Path, port: int, bin_dir: Path, run_as: list[str]) -> None:
        self.root = root
        self.port = port
        self.bin_dir = bin_dir
        self._run_as = run_as
        self._admin: Any = None

    def url(self, database: str = "postgres") -> str:
        """The URL of ``database`` on this cluster (user ``postgres``, no password: trust)."""
        return f"postgresql://{SERVER_USER}@127.0.0.1:{self.port}/{database}"

    def _sql(self, statement: str) -> None:
        import psycopg

        if self._admin is None:
            self._admin = psycopg.connect(self.url(), autocommit=True)
        self._admin.execute(statement)

    def create_database(self, name: str, template: str = "template0") -> str:
        """Create an empty database ``name``; return its URL."""
        self._sql(f'CREATE DATABASE "{name}" TEMPLATE "{template}"')
        return self.url(name)

    def drop_database(self, name: str) -> None:
        """Drop ``name``, closing the connections still open to it."""
        self._sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def stop(self) -> None:
        """Stop the server (idempotent) and remove its folder."""
        if self._admin is not None:
            self._admin.close()
            self._admin = None
        if (self.root / "data" / "postmaster.pid").exists():
            subprocess.run(
                [*self._run_as, str(self.bin_dir / "pg_ctl"), "-D", str(self.root / "data")]
                + ["-m", "immediate", "-w", "stop"],
                capture_output=True,
                check=False,
            )
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> LocalCluster:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def _run(cmd: list[str], what: str, log: Path | None = None) -> None:
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip()[-1500:]
        if log is not None and log.is_file():
            tail += "\n" + log.read_text()[-1500:]
        raise ClusterError(f"{what} failed (exit {done.returncode}): {tail}")


def start_cluster(*, durable: bool = True) -> LocalCluster:
    """Start a new cluster in a temporary folder (see module docstring).

    ``durable=False`` turns off fsync (:data:`FAST_SETTINGS`): for tests, whose server is never
    crashed. The cluster is stopped at interpreter exit if :meth:`LocalCluster.stop` was not
    called.
    """
    bin_dir = find_bin_dir()
    root = Path(tempfile.mkdtemp(prefix="dip-rl-pg-"))
    run_as: list[str] = []
    if os.geteuid() == 0:
        try:
            user = pwd.getpwnam(SERVER_USER)
        except KeyError:
            shutil.rmtree(root, ignore_errors=True)
            raise ClusterError(
                f"running as root, and initdb refuses root, but there is no {SERVER_USER!r} user "
                f"to run the server as; {INSTALL_HINT} (the Debian package creates the user)"
            ) from None
        os.chown(root, user.pw_uid, user.pw_gid)
        runuser = shutil.which("runuser")
        if runuser is None:
            raise ClusterError("running as root needs runuser (util-linux) to start PostgreSQL")
        run_as = [runuser, "-u", SERVER_USER, "--"]
    port = free_port()
    cluster = LocalCluster(root, port, bin_dir, run_as)
    data, log = root / "data", root / "server.log"
    settings = [f"-c {s}" for s in ("listen_addresses=127.0.0.1", "max_connections=200")]
    if not durable:
        settings += [f"-c {s}" for s in FAST_SETTINGS]
    try:
        _run(
            [*run_as, str(bin_dir / "initdb"), "-D", str(data), "-A", "trust", "-U", SERVER_USER]
            + ["-E", "UTF8", "--locale=C", "--no-sync"],
            "initdb",
        )
        _run(
            [*run_as, str(bin_dir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-t", "60"]
            + ["-o", f"-p {port} -k {root} " + " ".join(settings), "start"],
            "pg_ctl start",
            log,
        )
    except BaseException:
        cluster.stop()
        raise
    atexit.register(cluster.stop)
    return cluster
