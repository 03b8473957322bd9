"""Golden bytes: the synthetic generator and the converter write exactly these files.

Every refactor and speed-up must keep them (the format's promise: same input and options,
byte-identical output). The source hashes were recorded before the package was split into
subpackages and hold after it; the shard hashes were recorded anew for format version 2
(JSON without null keys, member digests in the tables, hashed file names), and those of
KITTI's default split when it became ``train`` like SAV's (format version 3). They depend on the codecs of the installed opencv
(libjpeg-turbo, libpng/zlib) and pyarrow (zstd): if a dependency upgrade changes them,
check the bytes differ only by the codec, then record them anew, in a commit that says so.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import KITTI_SAMPLE, SAV_SAMPLE
from monobev_data.pipeline.cli import app

SOURCES = {  # synth kitti --frames 6 --seed 3 --size 320x120; synth sav --frames 5 --seed 4 --size 320x180
    "sk/ImageSets/train.txt": "bc9b3771126dd5fb58b7097c53c65a5319448abbcf3e78ef56050eea6b82d309",
    "sk/ImageSets/trainval.txt": "55aefd4544b9654da698fc58ae6cdd7b3e8a5ace916eae1d67980fe0ee6bdb56",
    "sk/ImageSets/val.txt": "d43f5cceb2862f25465c5b0f134af8471351add9fb11bd8511c4f1308b7101a4",
    "sk/training/calib/000000.txt": "2d450ee7a0d7bba889775ae85f2a92ba75b6b2efd1ad88894761bb21cde743a1",
    "sk/training/calib/000001.txt": "2d450ee7a0d7bba889775ae85f2a92ba75b6b2efd1ad88894761bb21cde743a1",
    "sk/training/calib/000002.txt": "2d450ee7a0d7bba889775ae85f2a92ba75b6b2efd1ad88894761bb21cde743a1",
    "sk/training/calib/000003.txt": "2d450ee7a0d7bba889775ae85f2a92ba75b6b2efd1ad88894761bb21cde743a1",
    "sk/training/calib/000004.txt": "2d450ee7a0d7bba889775ae85f2a92ba75b6b2efd1ad88894761bb21cde743a1",
    "sk/training/calib/000005.txt": "2d450ee7a0d7bba889775ae85f2a92ba75b6b2efd1ad88894761bb21cde743a1",
    "sk/training/image_2/000000.png": "569700330958f8cb16f66140c23b813daa879aff621062fcc91a90426934fe73",
    "sk/training/image_2/000001.png": "6a2688e961975ed52c76c28665947102af9957a3c05a54aca0294387d659caa7",
    "sk/training/image_2/000002.png": "43b3b9721a10413b0ad6e88cbabb6df560268d71b3e57a06f90db5b50883be8e",
    "sk/training/image_2/000003.png": "7a73bacb75f2ffeee5f1ee4b17d3de5066ca573f67a4cf431d0f9d70f42e5d4a",
    "sk/training/image_2/000004.png": "cf183b739347642f3f2da226978a2e217da3cd0e14c06cb0a6570544fab5f26f",
    "sk/training/image_2/000005.png": "e8c6c208dce9b80f0d402914ddccf1fdc78262479864e028dc86dc0c52847714",
    "sk/training/label_2/000000.txt": "8dc48deecaa6893f97ce39d4707525d5995105a8e8e14f8bda77ae32cbfe83e3",
    "sk/training/label_2/000001.txt": "2df5ff4e7e897bc8fa5020ef6f9db576ecbb19b3bfa064eeccc4b5950b1fdefa",
    "sk/training/label_2/000002.txt": "1bb481aba6d2b3b29665848a6265b2c8f9a0ec061d23d0affbf9259f80172048",
    "sk/training/label_2/000003.txt": "21fd7d1a60787749c8368718e307cf2f76adbad537a72fd019101697a7de5cb4",
    "sk/training/label_2/000004.txt": "a0b4e0be9792e8e9334c41e89bac34882047990dfcaf2f893f9810fa626ade5f",
    "sk/training/label_2/000005.txt": "733ff6884c2fba709bb4137b980afba1d2a73a5518e1a7fc76e91a821e33b966",
    "ss/000000.jpg": "71857f77b1af40be442179a523ae83568745f177831867226d6501bf83555a57",
    "ss/000000_b.jpg": "d56e05e58b9a3b72dd52df09da770968c2f44c22b9fc1c5b3bf21781426d779a",
    "ss/000001.jpg": "a02133c6ee8112101875d4b6604e2d4d069d4e382a3e1f3db566d75082b145b2",
    "ss/000001_b.jpg": "d1487907711e1a91432f61879567751e8384b1df36702de084eb7083ea9ff9f0",
    "ss/000002.jpg": "0a8a7142c252191e7c826f986fd02e481f2b56457d774573183eaf505eb39242",
    "ss/000002_b.jpg": "7c5a527e47205588f0c342ef99aa37e6db2623660334aaf82a3663d167e2c712",
    "ss/000003.jpg": "ca8c36b94904c23d03bf4215b9bd66aa0362d7a2a0782d7d8444dbce97f48aef",
    "ss/000003_b.jpg": "62028eb127d7e92fca2e2cc84e81e70c21b1b9899db5397a08a90ae5fbf7f8d7",
    "ss/000004.jpg": "bdbef79bc002b547841b09eae5c6b4af726ee682cf74e4a14e99a2ba7980cf44",
    "ss/000004_b.jpg": "735830044ccc944cee51ba994d5dcb5f8e6f204c0f2fc061b036e5d96e3951f9",
    "ss/annotations.txt": "9c70f6a2b7e45227eba51b8430adce8008069f37f6d61674568caec92be9f2a1",
}

SHARDS = {  # every shard and table of five conversions (see the test)
    "k_jpg/shards/train-000000-158e8c1471a1.tar": "158e8c1471a1dbecc421c4ae9d2f08f782793685eb4cbbd21653cac92a040e89",
    "k_jpg/shards/train-000001-2f8fed493ac6.tar": "2f8fed493ac6756806e86592d4201190c9ee34069c238a567ff686a73c573c8d",
    "k_jpg/shards/train-000002-06a5bb7d3bfb.tar": "06a5bb7d3bfbc292d3cbc6564f3f31d7f5e328ba2dc83ef30905f6e6f8d27a3a",
    "k_jpg/tables/train-000000-095bdd39ac52.parquet": "095bdd39ac529c4f167c3a273faac9de8187569f286643da6819edd1984c548d",
    "k_jpg/tables/train-000001-e49846e166d3.parquet": "e49846e166d309f428417b329de0b912a67c49382bd43e65deb134ea3269ed48",
    "k_jpg/tables/train-000002-67140e31bcf0.parquet": "67140e31bcf05b5355aabc9f2d7fe6764a600678dd1d011ea7994cfeafa1daef",
    "k_png/shards/train-000000-fc9caed2b84b.tar": "fc9caed2b84b4c1db6b9ed1499c74958a0e4bd832cfd0ef21932c18effc401d9",
    "k_png/tables/train-000000-9c06d75db7dd.parquet": "9c06d75db7dd95c8b8bd683f2f70d545e8c3288d3fce3575d290c9030969f30c",
    "s_real/shards/train-000000-516460b2c89e.tar": "516460b2c89e86117a887c9d025982a7f35618760cc7070c032a158bac981d88",
    "s_real/tables/train-000000-192c1b103389.parquet": "192c1b1033894c94d682d773cc74a7c404ff71eff7e6cb872a412972c9115128",
    "sk_out/shards/train-000000-ed16f31c0767.tar": "ed16f31c0767135a4ee52d31da870d63e418de39faa57568615749dbddb293d4",
    "sk_out/shards/val-000000-9ca0f542d245.tar": "9ca0f542d245f6747f867f17845853eadb1adb85fb577fc78dfa5545b185c1e9",
    "sk_out/tables/train-000000-3878da3690f5.parquet": "3878da3690f5ce4e9f416ef1ec5b5d7854110d384c0ef36022d6c533e7375475",
    "sk_out/tables/val-000000-bf59d02bedfa.parquet": "bf59d02bedfaf18069d25fb7159fdb36ad5cc936769cd8d663260b3012471942",
    "ss_out/shards/train-000000-c42a45f88dfd.tar": "c42a45f88dfd58dde34ee8219ebb4886c54934be96112332b0007598ba0c50c5",
    "ss_out/shards/train-000001-7d1e39fa95ad.tar": "7d1e39fa95add8f483246489ae59db3f903ece7be26d00a4a6264443fe58cf53",
    "ss_out/tables/train-000000-14c0dc299766.parquet": "14c0dc299766bbcfa49d2be1f2ceb0f8b8a5acb3699b4cf46e0e81f96144f938",
    "ss_out/tables/train-000001-1d9b74ed7a1c.parquet": "1d9b74ed7a1cd2a9503b4b3cd7c1cd3938983ea5a6a4458163a7a0a0cb75bb61",
}


def _run(*args) -> None:
    r = CliRunner().invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output



@pytest.fixture(scope="module")
def written(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("golden")
    _run("synth", "kitti", out / "sk", "--frames", 6, "--seed", 3, "--size", "320x120")
    _run("synth", "sav", out / "ss", "--frames", 5, "--seed", 4, "--size", "320x180")
    return out


def test_synthetic_sources_are_byte_identical(written):
    got = {str(p.relative_to(written)): hashlib.sha256(p.read_bytes()).hexdigest()
           for p in sorted(written.rglob("*")) if p.is_file()}
    assert got == SOURCES


def test_converted_shards_and_tables_are_byte_identical(written, tmp_path):
    if not (KITTI_SAMPLE.exists() and SAV_SAMPLE.exists()):
        pytest.skip(f"real sample data not present at {KITTI_SAMPLE.parent}")
    _run("convert", "kitti", KITTI_SAMPLE, tmp_path / "k_png", "--workers", 1, "--image-format", "png")
    _run("convert", "kitti", KITTI_SAMPLE, tmp_path / "k_jpg", "--workers", 1, "--shard-size", 4)
    _run("convert", "sav", SAV_SAMPLE, tmp_path / "s_real", "--workers", 1)
    _run("convert", "kitti", written / "sk", tmp_path / "sk_out", "--workers", 1, "--split", "train,val", "--shard-size", 8)
    _run("convert", "sav", written / "ss", tmp_path / "ss_out", "--workers", 2, "--shard-size", 8)
    got = {str(p.relative_to(tmp_path)): hashlib.sha256(p.read_bytes()).hexdigest()
           for p in sorted(tmp_path.rglob("*")) if p.suffix in (".tar", ".parquet")}
    assert got == SHARDS
