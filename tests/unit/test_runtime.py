"""The service runtime tells a user when a service is cut off from every router and peer."""
import logging

from common.runtime import Service, add_service_arguments
from rws.testing.live import free_port


def test_a_service_with_a_wrong_endpoint_says_it_is_connected_to_nothing(caplog):
    import argparse
    parser = argparse.ArgumentParser()
    add_service_arguments(parser)
    # a port nothing listens on, no scouting: this session finds no one
    args = parser.parse_args(["--mode", "peer", "--connect", f"tcp/127.0.0.1:{free_port()}", "--no-multicast-scouting",
                              "--namespace", "rws-test-alone"])
    service = Service("tracker", args)
    logging.getLogger().addHandler(caplog.handler)    # a Service sets up logging afresh (basicConfig force)
    try:
        with caplog.at_level(logging.INFO, logger="common.runtime"):
            service.ready()
            service._warn_if_alone()
        text = caplog.text
        assert "connected to 0 router(s) and 0 peer(s)" in text
        assert "connected to no router or peer" in text and "127.0.0.1" in text
    finally:
        service.close()
