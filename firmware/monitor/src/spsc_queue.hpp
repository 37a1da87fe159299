// Bounded lock-free single-producer single-consumer ring of fixed-size items. The producer never
// blocks: a full ring refuses the item and counts it.
#ifndef BC_SPSC_QUEUE_HPP
#define BC_SPSC_QUEUE_HPP

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <memory>

namespace beamcal {

template <typename T>
class SpscQueue {
public:
    explicit SpscQueue(std::size_t capacity) : capacity_(capacity + 1), slots_(new T[capacity + 1]) {}

    // Producer. `fill` writes the item in place (no copy of a half-written item is ever seen).
    template <typename Fill>
    bool push(Fill &&fill) {
        const std::size_t tail = tail_.load(std::memory_order_relaxed);
        const std::size_t next = tail + 1 == capacity_ ? 0 : tail + 1;
        if (next == head_.load(std::memory_order_acquire)) {
            dropped_.fetch_add(1, std::memory_order_relaxed);
            return false;
        }
        fill(slots_[tail]);
        tail_.store(next, std::memory_order_release);
        pushed_.fetch_add(1, std::memory_order_relaxed);
        return true;
    }

    // Consumer: the oldest item or nullptr; pop() releases it.
    const T *front() const {
        const std::size_t head = head_.load(std::memory_order_relaxed);
        if (head == tail_.load(std::memory_order_acquire)) {
            return nullptr;
        }
        return &slots_[head];
    }
    void pop() {
        const std::size_t head = head_.load(std::memory_order_relaxed);
        head_.store(head + 1 == capacity_ ? 0 : head + 1, std::memory_order_release);
    }

    std::uint64_t dropped() const { return dropped_.load(std::memory_order_relaxed); }
    std::uint64_t pushed() const { return pushed_.load(std::memory_order_relaxed); }
    std::size_t capacity() const { return capacity_ - 1; }

private:
    const std::size_t capacity_;
    std::unique_ptr<T[]> slots_;
    alignas(64) std::atomic<std::size_t> head_{0};
    alignas(64) std::atomic<std::size_t> tail_{0};
    alignas(64) std::atomic<std::uint64_t> dropped_{0};
    std::atomic<std::uint64_t> pushed_{0};
};

}  // namespace beamcal

#endif
