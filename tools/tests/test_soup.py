"""tools/soup.py: the weight average worked out by hand, and the refusals that name the file."""
import torch
from safetensors.torch import load_file, save_file

import soup


def write(dir, name, tensors, config="preset: lite\n"):
    p = dir / f"{name}.safetensors"
    save_file(tensors, str(p))
    (dir / f"{name}.yaml").write_text(config)
    return p


def test_mean_by_hand(tmp_path):
    a = write(tmp_path, "a", {"w": torch.tensor([1.0, 2.0]), "bn.num_batches_tracked": torch.tensor(7)})
    b = write(tmp_path, "b", {"w": torch.tensor([3.0, -2.0]), "bn.num_batches_tracked": torch.tensor(7)})
    c = write(tmp_path, "c", {"w": torch.tensor([2.0, 3.0]), "bn.num_batches_tracked": torch.tensor(7)})
    out = tmp_path / "soup.safetensors"
    assert soup.main([str(out), str(a), str(b), str(c)]) == 0
    got = load_file(str(out))
    assert got["w"].tolist() == [2.0, 1.0]
    assert got["bn.num_batches_tracked"].item() == 7 and got["bn.num_batches_tracked"].dtype == torch.int64
    assert (tmp_path / "soup.yaml").read_text() == "preset: lite\n"


def test_refusals_name_the_file(tmp_path, capsys):
    a = write(tmp_path, "a", {"w": torch.zeros(2)})
    shape = write(tmp_path, "shape", {"w": torch.zeros(3)})
    names = write(tmp_path, "names", {"v": torch.zeros(2)})
    other = write(tmp_path, "other", {"w": torch.zeros(2)}, config="preset: base\n")
    out = str(tmp_path / "out.safetensors")
    assert soup.main([out, str(a), str(shape)]) == 1
    assert "shape.safetensors: w is (3,)" in capsys.readouterr().err
    assert soup.main([out, str(a), str(names)]) == 1
    assert "names.safetensors: tensor names differ" in capsys.readouterr().err
    assert soup.main([out, str(a), str(other)]) == 1
    assert "other.yaml differs" in capsys.readouterr().err
    assert soup.main([out, str(a), str(tmp_path / "missing.safetensors")]) == 1
    assert soup.main([str(a), str(a), str(shape)]) == 2
    assert not (tmp_path / "out.safetensors").exists()
