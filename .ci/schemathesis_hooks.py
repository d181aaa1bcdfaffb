# Loaded by .ci/schemathesis.sh (SCHEMATHESIS_HOOKS). Changes nothing schemathesis sends or checks.
#
# schemathesis' HTTP client (requests) is not a WebSocket client: after a `101 Switching
# Protocols` from /v1/sessions/{id}/stream or /watch it returns the connection, upgraded, to its
# pool, and the next request on it reads the server's WebSocket frames as an HTTP response
# ("Connection aborted", the frames' bytes as the status line). A WebSocket client owns the
# connection from the 101 on; this hook does what a client that has finished with it must do:
# close it, so the next request opens a fresh one.
from schemathesis import hook


def _close_upgraded(response, *args, **kwargs):
    if response.status_code == 101:
        connection = getattr(response.raw, "connection", None)
        if connection is not None:
            connection.close()
    return response


@hook
def before_call(context, case, kwargs):
    hooks = kwargs.setdefault("hooks", {})
    responses = hooks.setdefault("response", [])
    if _close_upgraded not in responses:
        responses.append(_close_upgraded)
