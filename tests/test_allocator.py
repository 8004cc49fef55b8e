from lidarplace.models import allocator


def test_freed_memory_is_kept_on_glibc_unless_the_environment_says_no(monkeypatch):
    allocator.keep_freed_memory.cache_clear()
    monkeypatch.setenv("LIDARPLACE_KEEP_FREED_MEMORY", "0")
    assert allocator.keep_freed_memory() is False
    allocator.keep_freed_memory.cache_clear()
    monkeypatch.delenv("LIDARPLACE_KEEP_FREED_MEMORY")
    assert allocator.keep_freed_memory() is True  # these machines run glibc
