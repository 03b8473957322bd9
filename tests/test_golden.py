"""Golden bytes: the synthetic generator and the converter write exactly these files.

Every refactor and speed-up must keep them (the format's promise: same input and options,
byte-identical output). The hashes were recorded before the package was split into
subpackages and hold after it. They depend on the codecs of the installed opencv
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

SHARDS = {  # every shard and table of five conversions (see _convert)
    "k_jpg/training-000000.parquet": "0e84f02a8df85add2b40d5b6cd4fdb705ffb77a3f9d2661f49df91fe1120d1c5",
    "k_jpg/training-000000.tar": "75015cc168e457ba475d1fc9064755bdb0a98941385a1499402a133f90ef50ae",
    "k_jpg/training-000001.parquet": "31cb96e8d7b056690a0cf502a88dc7c2eb2a7a3e01362554a2842123ee7016d3",
    "k_jpg/training-000001.tar": "1c389a62b75755f011769b083133424270079663058f50780b2dd80be55ec876",
    "k_jpg/training-000002.parquet": "178e4dd72ebe5c4fa3c7dc8c76cc62f89d54f4047accc7ec03fa162972ce65d8",
    "k_jpg/training-000002.tar": "059484b240cf8a0e29237d14d200d2753844a7398b5dbadbd4d5fa5a6e442dbc",
    "k_png/training-000000.parquet": "d17053d5d599cfc201cee772a009e84f4e64716ebf4316969fffa3f8c8a67786",
    "k_png/training-000000.tar": "1fd9ce04f7a4ca05278553aee87192994ad48d15985d691fede5a532c405a783",
    "s_real/train-000000.parquet": "4f77a46e0dce3fc123f0159dd9b0ce09fe4fae9b83aa7e0001e5edf62096956d",
    "s_real/train-000000.tar": "3492230ec0663866e5f6ea2cff8254c74d6bceb88e498c5771949d46c3f22ea3",
    "sk_out/train-000000.parquet": "09b19cb44cefb32f75eb057d1b9229ec566f01fce3a626ad6f5ac7dccd818746",
    "sk_out/train-000000.tar": "9ecff47d715338631b376ecb28674bbe8576ef89191f4b20021d478e32715818",
    "sk_out/val-000000.parquet": "92f0e91c35192d2c5bde243252235b31d6d3000f918a26ae7cf23c480ca49dce",
    "sk_out/val-000000.tar": "5d67dd473372f291bd17456007344a4b2eb852a60518e3ae00f5119c5c57c46a",
    "ss_out/train-000000.parquet": "925a33116bbd1bcffdae8302625b6db5f89037d4a982cce7e264d06534aaa9a4",
    "ss_out/train-000000.tar": "4fb069c6c181b2796ee8b1af7e5769a3bc0adba53669b02657ec20a7564e3508",
    "ss_out/train-000001.parquet": "9debbd06adfeeff0cff02f0c46195a16e6e8f33fbc3b3e9c4343a0db61b856da",
    "ss_out/train-000001.tar": "75c48a22a2c6c1b968fadff4101421d04a9e11845ce0ccae4ae04b27750b304a",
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
