"""Port layout: PX4's layout for small swarms, no collision up to 250 vehicles."""

import pytest

from loadshare.bridge.ports import PortLayout
from loadshare.bridge.scenario import NetworkConfig


def test_px4_layout_for_small_swarms():
    lay = PortLayout(NetworkConfig(), 8)
    assert [lay.offboard_port(i) for i in range(8)] == list(range(14540, 14548))
    assert [lay.local_port(i) for i in range(8)] == list(range(14580, 14588))
    assert lay.agent_url(3) == "udpin:127.0.0.1:14543"
    assert lay.zenoh_endpoint(2) == "tcp/127.0.0.1:7449"


@pytest.mark.parametrize("n", [10, 11, 40, 41, 100, 250])
def test_no_collisions_up_to_250(n):
    lay = PortLayout(NetworkConfig(), n)
    udp = [lay.offboard_port(i) for i in range(n)] + [lay.local_port(i) for i in range(n)] + [lay.gcs_port]
    assert len(set(udp)) == len(udp)  # every UDP port distinct, the GCS port included
    tcp = [lay.zenoh_port(i) for i in range(n)]
    assert len(set(tcp)) == n


def test_vehicle_ten_skips_the_gcs_port():
    lay = PortLayout(NetworkConfig(), 12)
    assert lay.offboard_port(9) == 14549 and lay.offboard_port(10) == 14551


def test_layout_beyond_65535_is_refused():
    with pytest.raises(ValueError):
        PortLayout(NetworkConfig(offboard_base_port=65500, local_base_port=65400), 100)
