"""Tables that spell out kraken.scene.codes' integers elsewhere must match the IntEnums."""

from kraken.scene.codes import ObjectType


def test_inspect_type_names_are_the_object_types():
    # kraken.inspect.reports spells them out so that `kraken inspect ls` starts without numpy.
    from kraken.inspect.reports import TYPE_NAMES

    assert {int(t): t.name.lower() for t in ObjectType} == TYPE_NAMES


def test_per_type_tables_key_by_the_enum():
    from kraken.inspect.draw import AGENT_COLORS
    from kraken.metrics.gmp import GmpConfig, GmpTypeConfig

    assert set(AGENT_COLORS) == set(ObjectType) - {ObjectType.UNSET}
    vehicle, pedestrian, cyclist = (GmpTypeConfig(threshold=x) for x in (1.0, 2.0, 3.0))
    config = GmpConfig(vehicle=vehicle, pedestrian=pedestrian, cyclist=cyclist)
    assert [config.for_type(t) for t in ObjectType] == [None, vehicle, pedestrian, cyclist, None]
