"""Start and stop one viser server, reachable only from this machine.

viser listens on its own port and thread. We bind it to 127.0.0.1 (the participant's browser
reaches it through `server.stream.proxy`, never directly), never offer viser's public share
tunnel, and keep viser's own GUI out of the participant's sight.
"""

from __future__ import annotations

import viser

from server.stream import viser_adapter  # refuses, at import, any viser but the pinned one

LOOPBACK = "127.0.0.1"


class _LocalViserServer(viser.ViserServer):
    """A ViserServer whose share tunnel can never open.

    viser registers its ShareUrlRequest handler as a call to `self.request_share_url`, so
    overriding the method makes a client's share request (the button is hidden anyway, but a
    crafted message could still ask) a no-op instead of a tunnel to share.viser.studio."""

    def request_share_url(self, verbose: bool = True) -> str | None:
        return None


class ViserHost:
    """One running viser server on 127.0.0.1 and a free port.

    >>> host = ViserHost()      # started
    >>> host.port, host.server  # the port the proxy forwards to, the viser API
    >>> host.stop()
    """

    def __init__(self, label: str | None = None) -> None:
        # port=0: the OS picks a free port; viser reports the port it actually bound.
        self.server: viser.ViserServer = _LocalViserServer(
            host=LOOPBACK, port=0, label=label, verbose=False
        )
        self._stopped = False
        try:  # the internals the view uses, before the proxy is given its port
            viser_adapter.check_server(self.server)
        except viser_adapter.ViserMismatch:
            self.stop()
            raise
        self.port: int = self.server.get_port()
        self.server.gui.configure_theme(
            control_layout="floating",
            show_logo=False,
            show_share_button=False,
            dark_mode=False,
        )
        # The participant sees only the 3D view: keep viser's (empty) control panel folded.
        self.server.gui.main_panel.minimize()

    @property
    def url(self) -> str:
        return f"http://{LOOPBACK}:{self.port}/"

    def stop(self) -> None:
        """Stop the server and its threads; safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        self.server.stop()

    def __enter__(self) -> ViserHost:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
