import dataclasses

from cbfirl.airl import AIRLConfig
from cbfirl.barrier import BarrierConfig
from cbfirl.cbf_loss import CBFIRLConfig
from studies.keys import NEUTRAL, key_content


def test_added_fields_stay_out_of_the_keys_until_they_change():
    assert not set(NEUTRAL[AIRLConfig]) & set(key_content(AIRLConfig()))
    assert not set(NEUTRAL[CBFIRLConfig]) & set(key_content(CBFIRLConfig()))
    assert not set(NEUTRAL[BarrierConfig]) & set(key_content(BarrierConfig()))
    assert key_content(AIRLConfig(generator="trpo"))["generator"] == "trpo"
    authors = key_content(BarrierConfig(loss="authors", dangerous_set="contact", top_k=12))
    assert authors["loss"] == "authors" and authors["top_k"] == 12


def test_a_nested_config_counts_by_its_own_content():
    trpo = dataclasses.replace(AIRLConfig().trpo, max_kl=0.02)
    content = key_content(AIRLConfig(trpo=trpo))
    assert content["trpo"]["max_kl"] == 0.02  # the TRPO settings join the key once changed
    assert "trpo" not in key_content(AIRLConfig())


def test_a_neutral_value_is_the_default_it_was():
    """Each neutral value is the field's default: a changed default gets a key of its own."""
    for config, neutral in NEUTRAL.items():
        defaults = dataclasses.asdict(config())
        for name, value in neutral.items():
            assert defaults[name] == value, (config.__name__, name)
