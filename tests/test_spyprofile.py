"""The profile harness's grouping of sampled stacks (hil.analysis.spyprofile.part_of): each stack to its node."""

from __future__ import annotations

from hil.analysis.spyprofile import PARTS, part_of


def _stack(*names: str) -> list[str]:
    return [f"{n} " for n in ("<module>", "run_lockstep", "simulate", *names)]


def test_stacks_go_to_their_node_and_part() -> None:
    assert part_of(_stack("PlantNode.step", "Plant.step", "advance")) == PARTS[0]
    assert part_of(_stack("PlantNode.step", "Node.send", "Codec.encode_si")) == PARTS[1]
    assert part_of(_stack("PlantNode.step", "Node.drain", "Node._take", "E2EReceiver.check")) == PARTS[2]
    assert part_of(_stack("PlantNode.step")) == PARTS[3]
    assert part_of(_stack("RecorderNode.drain", "CandumpWriter.on_message_received")) == PARTS[4]
    assert part_of(_stack("EcuNode.step", "Node.drain", "Node._take", "EcuNode._consume")) == PARTS[5]
    assert part_of(_stack("EcuNode.step", "Node.wait_for_frame")) == PARTS[5]
    assert part_of(_stack("EcuNode.step", "EcuNode._send_frames", "Node.send")) == PARTS[6]  # the ECU's own send
    assert part_of(_stack("SimBus.recv")) == PARTS[7]


def test_a_name_must_match_whole() -> None:
    assert part_of(_stack("PlantNode.stepper")) == PARTS[7]  # not PlantNode.step
