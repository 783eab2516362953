"""The mapping stage's loop over models, on a hand-made mapper."""

from groupmatch.mapping import separate_models


def test_each_model_is_mapped_from_the_images_no_model_holds():
    # a mapper that registers the images of the first part it can start from; "x" never registers
    parts = [["a1", "a2", "a3", "a4"], ["b1", "b2", "b3"], ["c1", "c2"], ["x"]]
    calls = []

    def map_images(names):
        calls.append(list(names))
        for part in parts:
            registered = [n for n in part if n in names]
            if len(registered) >= 2 and registered != ["x"]:
                return f"model of {part[0][0]}", set(registered)
        return None

    names = sorted(n for part in parts for n in part)
    models = separate_models(names, map_images, min_size=2)
    assert models == ["model of a", "model of b", "model of c"]
    assert calls == [
        names,
        ["b1", "b2", "b3", "c1", "c2", "x"],
        ["c1", "c2", "x"],
    ]  # "x" alone is fewer than min_size: no fourth call

    # a later model of fewer than min_size images is dropped, its images with it
    calls.clear()
    assert separate_models(names, map_images, min_size=3) == ["model of a", "model of b"]
    assert calls[-1] == ["c1", "c2", "x"] and len(calls) == 3
    calls.clear()
    assert separate_models(names, map_images, min_size=4) == ["model of a"]
    assert len(calls) == 2  # b dropped; then 3 images remain, fewer than min_size

    # the first model is kept whatever its size (as COLMAP keeps it)
    assert separate_models(["c1", "c2", "x", "y"], map_images, min_size=3) == ["model of c"]
    calls.clear()
    assert separate_models(["x", "y"], map_images, min_size=2) == []
    assert calls == [["x", "y"]]
